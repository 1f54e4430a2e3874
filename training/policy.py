"""Policies as plain pytrees, and their checkpoints (one format for PPO and the gradient path).

`MLPPolicy` is an `equinox.Module`: weights and biases of a multilayer perceptron, the
observation normalisation, the activation and the output squashing. PPO's flax actor (its mean)
and the gradient-trained policy both become one, so `training.evaluate` runs either the same
way. A checkpoint is a directory with ``policy.npz`` (the arrays) and ``policy.json`` (the
metadata: algorithm, env id and keywords, training record).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from epcjax.io import dumps

from .common import json_default

ACTIVATIONS = {"tanh": jnp.tanh, "relu": jax.nn.relu, "swish": jax.nn.swish, "elu": jax.nn.elu}


class MLPPolicy(eqx.Module):
    """a = squash(W_L act(... act(W_1 (obs - mean)/std + b_1) ...) + b_L).

    Attributes:
        weights, biases: per layer, W (n_in, n_out) and b (n_out,).
        obs_mean, obs_std: observation normalisation (obs units).
        activation: hidden activation name (`ACTIVATIONS`), static.
        squash: ``"clip"`` (clip to the action box), ``"tanh"`` (smooth, to [-1, 1]),
            ``"sigmoid"`` (to [0, 1]) or ``"argmax"`` (discrete), static.
        low, high: the action box (for ``"clip"``), static tuples.
    """

    weights: list
    biases: list
    obs_mean: Float[Array, " o"]
    obs_std: Float[Array, " o"]
    activation: str = eqx.field(static=True, default="tanh")
    squash: str = eqx.field(static=True, default="clip")
    low: tuple = eqx.field(static=True, default=(-1.0,))
    high: tuple = eqx.field(static=True, default=(1.0,))

    def raw(self, obs) -> Array:
        """The last layer's output before the squashing; ``obs`` (..., o) must be finite (a NaN or
        inf entry raises, also under ``jit``/``vmap``: `equinox.error_if`), and o must be the
        policy's observation size (ValueError)."""
        obs = jnp.asarray(obs, float)
        if obs.shape[-1:] != self.obs_mean.shape:
            raise ValueError(f"MLPPolicy expects observations of size {self.obs_mean.shape[0]} (last axis), "
                             f"got shape {obs.shape}")  # fmt: skip
        obs = eqx.error_if(obs, ~jnp.all(jnp.isfinite(obs)),
                           f"MLPPolicy: an observation entry is NaN or inf (of {self.obs_mean.shape[0]} entries; "
                           "the env's observations are always finite)")  # fmt: skip
        h = (obs - self.obs_mean) / self.obs_std
        act = ACTIVATIONS[self.activation]
        n = len(self.weights)
        for i, (W, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ W + b
            if i < n - 1:
                h = act(h)
        return h

    def __call__(self, obs) -> Array:
        out = self.raw(obs)
        if self.squash == "argmax":
            return jnp.argmax(out, axis=-1)
        if self.squash == "tanh":
            return jnp.tanh(out)
        if self.squash == "sigmoid":
            return jax.nn.sigmoid(out)
        return jnp.clip(out, jnp.asarray(self.low), jnp.asarray(self.high))

    @classmethod
    def init(cls, key, obs_dim: int, act_dim: int, hidden=(64, 64), activation="tanh", squash="tanh",
             low=(-1.0,), high=(1.0,), out_scale: float = 0.01, obs_mean=None, obs_std=None) -> "MLPPolicy":  # fmt: skip
        """Glorot-uniform hidden layers, a small last layer (``out_scale``) so that the initial
        policy is near zero."""
        sizes = [obs_dim, *hidden, act_dim]
        keys = jax.random.split(key, len(sizes) - 1)
        Ws, bs = [], []
        for i, k in enumerate(keys):
            lim = np.sqrt(6.0 / (sizes[i] + sizes[i + 1]))
            W = jax.random.uniform(k, (sizes[i], sizes[i + 1]), minval=-lim, maxval=lim)
            if i == len(keys) - 1:
                W = W * out_scale
            Ws.append(W)
            bs.append(jnp.zeros(sizes[i + 1]))
        m = jnp.zeros(obs_dim) if obs_mean is None else jnp.asarray(obs_mean, float)
        s = jnp.ones(obs_dim) if obs_std is None else jnp.asarray(obs_std, float)
        return cls(Ws, bs, m, s, activation, squash, tuple(float(v) for v in low), tuple(float(v) for v in high))


def from_rejax_ppo(algo, train_state) -> MLPPolicy:
    """The mean of rejax PPO's Gaussian (or the argmax of its categorical) actor as an
    `MLPPolicy` (with rejax's running observation normalisation, if it was on)."""
    p = jax.device_get(train_state.actor_ts.params)["params"]
    feats = p["features"]
    names = sorted(feats, key=lambda s: int(s.split("_")[-1]))
    Ws = [jnp.asarray(feats[n]["kernel"], float) for n in names]
    bs = [jnp.asarray(feats[n]["bias"], float) for n in names]
    head = p["action_logits"] if "action_logits" in p else p["action_mean"]
    Ws.append(jnp.asarray(head["kernel"], float))
    bs.append(jnp.asarray(head["bias"], float))
    obs_dim = Ws[0].shape[0]
    if getattr(algo, "normalize_observations", False):
        rms = train_state.obs_rms_state
        mean = jnp.asarray(rms.mean, float)
        std = jnp.sqrt(jnp.asarray(rms.var, float) + 1e-8)
    else:
        mean, std = jnp.zeros(obs_dim), jnp.ones(obs_dim)
    act_name = getattr(algo.actor.activation, "__name__", "swish")
    space = algo.env.action_space(algo.env_params)
    if hasattr(space, "n"):
        return MLPPolicy(Ws, bs, mean, std, act_name, "argmax")
    low = tuple(np.asarray(space.low, float).reshape(-1).tolist())
    high = tuple(np.asarray(space.high, float).reshape(-1).tolist())
    return MLPPolicy(Ws, bs, mean, std, act_name, "clip", low, high)


def partition_weights(policy, mlp_of=lambda p: p):
    """``(trainable, static)`` halves of ``policy`` (`equinox.partition`): only the weights and
    biases of the `MLPPolicy` that ``mlp_of(policy)`` returns train (its observation
    normalisation and, for a residual policy, the baseline stay fixed)."""
    filt = jax.tree_util.tree_map(lambda _: False, policy)
    mlp = mlp_of(policy)
    filt = eqx.tree_at(lambda p: (mlp_of(p).weights, mlp_of(p).biases), filt,
                       (jax.tree_util.tree_map(lambda _: True, mlp.weights),
                        jax.tree_util.tree_map(lambda _: True, mlp.biases)))  # fmt: skip
    return eqx.partition(policy, filt)


def save(policy: MLPPolicy, path, meta: dict[str, Any]) -> Path:
    """Write ``path/policy.npz`` and ``path/policy.json``; returns the directory."""
    d = Path(path)
    d.mkdir(parents=True, exist_ok=True)
    arrays = {f"W{i}": np.asarray(W) for i, W in enumerate(policy.weights)}
    arrays.update({f"b{i}": np.asarray(b) for i, b in enumerate(policy.biases)})
    np.savez(d / "policy.npz", obs_mean=np.asarray(policy.obs_mean), obs_std=np.asarray(policy.obs_std), **arrays)
    m = dict(meta)
    m["policy"] = {"n_layers": len(policy.weights), "activation": policy.activation, "squash": policy.squash,
                   "low": list(policy.low), "high": list(policy.high)}  # fmt: skip
    (d / "policy.json").write_text(dumps(m, indent=2, default=json_default))
    return d


def load(path) -> tuple[MLPPolicy, dict]:
    """``(policy, meta)`` from a checkpoint directory (or its ``policy.json``/``policy.npz``).

    FileNotFoundError if there is none; ValueError naming the file if it is damaged (unreadable
    JSON or arrays, missing layers, shapes that do not chain)."""
    d = Path(path)
    if d.is_file():
        d = d.parent
    if not (d / "policy.json").exists():
        raise FileNotFoundError(f"no checkpoint at {d} (expected policy.json and policy.npz)")
    try:
        meta = json.loads((d / "policy.json").read_text())
        spec = meta["policy"]
        n = int(spec["n_layers"])
        with np.load(d / "policy.npz") as z:
            Ws = [jnp.asarray(z[f"W{i}"]) for i in range(n)]
            bs = [jnp.asarray(z[f"b{i}"]) for i in range(n)]
            mean, std = jnp.asarray(z["obs_mean"]), jnp.asarray(z["obs_std"])
        pol = MLPPolicy(Ws, bs, mean, std, spec["activation"], spec["squash"], tuple(spec["low"]), tuple(spec["high"]))
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as err:  # json, npz, zip
        raise ValueError(f"damaged checkpoint at {str(d)!r}: {type(err).__name__}: {err}") from None
    sizes = [mean.shape[0]] + [W.shape[1] for W in Ws]
    if any(W.shape[0] != sizes[i] or b.shape != (sizes[i + 1],) for i, (W, b) in enumerate(zip(Ws, bs))) or \
            std.shape != mean.shape:
        raise ValueError(f"damaged checkpoint at {str(d)!r}: layer shapes do not chain "
                         f"({[tuple(W.shape) for W in Ws]}, observation size {mean.shape})")  # fmt: skip
    return pol, meta

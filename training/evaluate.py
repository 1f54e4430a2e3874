"""Rollouts of policies in the env core, and the Table 5.1 indices of the Section 5.6 tests.

* `rollout`: one episode of ``policy(key, obs, state) -> action``, or of a `MemoryPolicy`
  (jitted chunks of a ``lax.scan`` over `ClutchCore.transition`, a tqdm bar), numpy logs per
  interval and on the fine grid (``n_sub`` points per interval);
* `batch_rollout`: the same, vmapped over PRNG keys (sensor noise, randomised plants);
* `as_loop_result`: the logs in the shape of `epcjax.control.loop.LoopResult`, so that
  `epcjax.control.benchmark.evaluate` computes the indices (MODEL.md 7), chi (5.31), the
  actuations (R7) and the air (R8) exactly as for the controllers of Table 5.1;
* `evaluate_tests`: both tests for one policy over seeds/plants -> per-member indices plus mean
  and spread.
"""

from __future__ import annotations

import abc
import time
from types import SimpleNamespace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from envs.core import TS, ClutchCore, EnvParams

class MemoryPolicy(eqx.Module):
    """Abstract: a policy that carries a memory from interval to interval (an observer's state).

    ``mem = init_memory(obs, state)`` at the episode start, then ``action, mem = act(key, obs,
    state, mem)`` every interval; `rollout` carries ``mem`` in its scan. A plain policy is a
    callable ``policy(key, obs, state) -> action``.
    """

    @abc.abstractmethod
    def init_memory(self, obs, state):
        """The memory at the episode's first interval (a pytree)."""

    @abc.abstractmethod
    def act(self, key, obs, state, mem):
        """``(action, mem')`` at this interval."""


def init_memory(policy, obs, state):
    """`MemoryPolicy.init_memory`, or ``()`` for a plain policy."""
    return policy.init_memory(obs, state) if isinstance(policy, MemoryPolicy) else ()


def act(policy, key, obs, state, mem):
    """``(action, mem')`` of a `MemoryPolicy` or of a plain policy (``mem`` passed through)."""
    if isinstance(policy, MemoryPolicy):
        return policy.act(key, obs, state, mem)
    return policy(key, obs, state), mem


LOG_KEYS = ("t", "x_ref", "x_pst", "p_ch", "valves_on", "t_off", "air_kg", "actuations", "reward_track",
            "reward_act", "reward_air", "reward_ic1", "failure", "ic1_violation", "x_fine", "solver_steps")  # fmt: skip


def _chunk(n: int, max_chunk: int) -> int:
    for c in range(min(n, max_chunk), 0, -1):
        if n % c == 0:
            return c
    return 1


_SCANS: dict = {}


def _make_scan(core: ClutchCore, policy, chunk: int, batch: bool):
    """Jitted ``run(policy, carry, params)`` (cached per core, chunk, batch: the policy is an
    argument, so new weights reuse the compilation)."""
    from envs.jit import jit

    key = (core, chunk, batch)
    if key in _SCANS:
        return _SCANS[key]

    def run(policy, carry, params: EnvParams):
        def body(c, _):
            key, obs, state, rew, mem = c
            key, k_act, k_step = jax.random.split(key, 3)
            a, mem = act(policy, k_act, obs, state, mem)
            obs, state, r, te, tr, info = core.transition(k_step, state, a, params)
            return (key, obs, state, rew + r, mem), {k: info[k] for k in LOG_KEYS} | {"reward": r,
                                                                                     "action": jnp.asarray(a, float)}

        return jax.lax.scan(body, carry, None, length=chunk)

    fn = jit(jax.vmap(run, in_axes=(None, 0, None)) if batch else run)
    _SCANS[key] = fn
    return fn


def rollout(core: ClutchCore, params: EnvParams, policy, key, n_steps: int | None = None, *, batch: bool = False,
            max_chunk: int = 300, progress: bool = True, desc: str = "rollout") -> dict:  # fmt: skip
    """Run ``n_steps`` intervals (default ``params.max_steps``) from ``reset(key)``; with
    ``batch``, ``key`` is a batch of keys (vmapped). Returns numpy logs (leading axes [batch,]
    step) plus ``wall_s`` and ``first_chunk_s`` (includes the compilation)."""
    from tqdm.auto import tqdm

    n_steps = int(np.asarray(params.max_steps)) if n_steps is None else int(n_steps)
    chunk = _chunk(n_steps, max_chunk)
    from envs.gym_env import compiled

    step_chunk = _make_scan(core, policy, chunk, batch)
    reset = compiled(core, batched=batch)[0]
    if batch:
        keys = jnp.asarray(key)
        k0, k1 = jax.vmap(lambda k: tuple(jax.random.split(k)))(keys)
        obs, state = reset(k0, params)
        carry = (k1, obs, state, jnp.zeros(keys.shape[0]), jax.vmap(lambda o, s: init_memory(policy, o, s))(obs, state))
    else:
        k0, k1 = jax.random.split(key)
        obs, state = reset(k0, params)
        carry = (k1, obs, state, jnp.zeros(()), init_memory(policy, obs, state))
    parts = []
    start = time.perf_counter()
    first = None
    with tqdm(total=n_steps, desc=desc, unit="Ts", disable=not progress, leave=False) as bar:
        for _ in range(n_steps // chunk):
            carry, logs = step_chunk(policy, carry, params)
            parts.append(jax.tree_util.tree_map(np.asarray, logs))
            if first is None:
                first = time.perf_counter() - start
            bar.update(chunk)
    wall = time.perf_counter() - start
    ax = 1 if batch else 0
    out = {k: np.concatenate([p[k] for p in parts], axis=ax) for k in parts[0]}
    out["return"] = np.asarray(carry[3])
    out["wall_s"] = wall
    out["first_chunk_s"] = first
    out["n_steps"] = n_steps
    out["reference"] = jax.tree_util.tree_map(np.asarray, carry[2].ref)
    return out


def as_loop_result(logs: dict, core: ClutchCore, member: int | None = None) -> SimpleNamespace:
    """One member's logs as a duck-typed `LoopResult` (columns on the fine grid, intervals)."""
    g = (lambda a: np.asarray(a)[member]) if member is not None else (lambda a: np.asarray(a))
    t_iv = g(logs["t"]) - TS  # info["t"] is the interval's end
    n_sub = g(logs["x_fine"]).shape[-1]
    t_f = (t_iv[:, None] + TS * np.arange(n_sub)[None, :] / n_sub).reshape(-1)
    ref = logs["reference"]  # a `Reference` with numpy leaves
    if member is not None and np.ndim(ref.t_start) > 1:
        ref = jax.tree_util.tree_map(lambda a: a[member], ref)
    x_ref = np.asarray(ref.value(t_f))
    air = np.concatenate([[0.0], np.cumsum(g(logs["air_kg"]))])
    cols = {"t": t_f, "x_ref": x_ref, "x_pst": g(logs["x_fine"]).reshape(-1), "mass_sl": air, "mass_bl": np.zeros_like(air)}
    iv = {"t": t_iv, "on": g(logs["valves_on"]), "t_off": g(logs["t_off"]), "result_code": g(logs["failure"]).astype(int),
          "num_steps": g(logs["solver_steps"])}  # fmt: skip
    wall = float(logs.get("wall_s", float("nan")))
    return SimpleNamespace(columns=cols, intervals=iv, Ts=TS, wall_s=wall, run_s=float("nan"),
                           first_chunk_s=float(logs.get("first_chunk_s") or float("nan")),
                           total_steps=int(np.sum(iv["num_steps"])), n_failed=int(np.sum(iv["result_code"] != 0)))  # fmt: skip


def evaluate_tests(core: ClutchCore, params: EnvParams, policy, keys, tests=("step", "engagement"), t_max=None,
                   progress: bool = True, desc: str = "") -> dict:  # fmt: skip
    """Both Section 5.6 tests for every key of ``keys`` (a batch: noise/plant draws).

    Returns ``{"members": [evaluate(...) per key], "logs": {test: logs}, "wall_s": ...}``;
    ``t_max`` [s] shortens each test (quick runs).
    """
    from epcjax.control.benchmark import evaluate

    from envs.gym_env import TEST_STEPS

    logs = {}
    for test in tests:
        n = TEST_STEPS[test] if t_max is None else min(TEST_STEPS[test], int(round(t_max / TS)))
        p = params.replace(ref_mode=test, max_steps=TEST_STEPS[test])
        logs[test] = rollout(core, p, policy, keys, n, batch=True, progress=progress, desc=f"{desc} {test}".strip())
    n_members = np.asarray(keys).shape[0]
    members = []
    for b in range(n_members):
        res = {test: as_loop_result(logs[test], core, b) for test in tests}
        members.append(evaluate(res))
    return {"members": members, "logs": logs, "wall_s": sum(l["wall_s"] for l in logs.values())}


def summarize(members: list[dict]) -> dict:
    """Mean and standard deviation over members of every index, chi, actuations and air; the
    fraction of members that meet each spec entry."""
    from epcjax.control import indices as I

    out = {}
    names = list(I.INDEX_NAMES) + ["chi", "actuations", "air_kg"]
    for n in names:
        v = np.array([float(m[n]) if m[n] is not None else np.nan for m in members], float)
        out[n] = {"mean": float(np.nanmean(v)) if np.any(np.isfinite(v)) else None,
                  "std": float(np.nanstd(v)) if np.any(np.isfinite(v)) else None,
                  "n_nan": int(np.sum(~np.isfinite(v)))}  # fmt: skip
    out["spec_pass_fraction"] = {n: float(np.mean([m["spec_pass"][n] for m in members])) for n in I.INDEX_NAMES}
    out["all_spec_fraction"] = float(np.mean([all(m["spec_pass"].values()) for m in members]))
    out["all_spec_but_eps2_fraction"] = float(np.mean([all(v for k, v in m["spec_pass"].items() if not k.startswith("eps2"))
                                                       for m in members]))  # fmt: skip
    return out


_RET_CACHE: dict = {}


class ObsPolicy(eqx.Module):
    """``policy(key, obs, state) = pol(obs)``: an observation-feedback policy (an `MLPPolicy`)."""

    pol: eqx.Module

    def __call__(self, key, obs, state):
        return self.pol(obs)


def episode_return(core: ClutchCore, params: EnvParams, policy, key, n_steps: int):
    """Undiscounted return of ``policy(key, obs, state)`` over ``n_steps`` transitions from
    ``reset(key)`` (pure, no auto-reset: jits, vmaps and differentiates; `eval_return` and
    bench/es_residual.py's fitness)."""
    k0, k1 = jax.random.split(key)
    obs, state = core.reset(k0, params)

    def body(c, k):
        obs, state, ret = c
        ka, ks = jax.random.split(k)
        obs, state, r, *_ = core.transition(ks, state, policy(ka, obs, state), params)
        return (obs, state, ret + r), None

    (_, _, ret), _ = jax.lax.scan(body, (obs, state, jnp.zeros(())), jax.random.split(k1, n_steps))
    return ret


def eval_return(core: ClutchCore, params: EnvParams, policy, keys, n_steps: int | None = None,
                fast_compile: bool = False) -> np.ndarray:  # fmt: skip
    """Undiscounted return of ``policy(key, obs, state)`` (an `equinox.Module`: its weights are
    an argument of the cached compilation) on one episode per key (vmapped ``lax.scan`` over
    ``n_steps``, default ``params.max_steps``; no auto-reset); ``fast_compile``: see
    `envs.jit.jit`."""
    from envs.jit import jit

    n = int(np.asarray(params.max_steps)) if n_steps is None else int(n_steps)
    ck = (core, n, bool(fast_compile))
    if ck not in _RET_CACHE:

        def run(policy, keys, params):
            return jax.vmap(lambda k: episode_return(core, params, policy, k, n))(keys)

        _RET_CACHE[ck] = jit(run, fast_compile=fast_compile)
    return np.asarray(_RET_CACHE[ck](policy, jnp.asarray(keys), params))

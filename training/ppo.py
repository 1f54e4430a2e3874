"""PPO with rejax (a maintained pure-JAX RL library) on the vmapped env core.

rejax's PPO (`rejax.PPO`: clipped surrogate, GAE, minibatch epochs, observation and reward
normalisation) runs fully jitted on `envs.gymnax_adapter.GymnaxClutch`, i.e. on
``jax.vmap(ClutchCore.step)``; by default as `training.timelimit_ppo.TimeLimitPPO`, which
bootstraps the value target of a time-limit (truncated) transition from the value of the
episode's last observation instead of treating it as terminal (``bootstrap_truncated=False``:
rejax's PPO as it is, every episode end terminal). `train_ppo` runs it in jitted chunks of
``chunk_steps`` env steps (one compilation, reused) so that the host can show a progress bar,
write a CSV log row, run a deterministic evaluation and save a checkpoint after every chunk.

Evaluation after each chunk: the deterministic policy (the Gaussian's mean, clipped) on
``eval_episodes`` held-out episodes of the training family (fixed seeds), mean return
(``eval_episodes=0``: none, NaN in the log, ``best/`` is the last chunk).

The default env keywords per model are `training.configs.train_config` (re-exported here).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from epcjax.io import dumps

from .common import check_int, jsonable, write_csv
from .configs import train_config  # re-exported: the default env keywords, `training.ppo.train_config`

PPO_DEFAULTS = dict(
    num_envs=32, num_steps=128, num_epochs=4, num_minibatches=8, learning_rate=3e-4, gamma=0.99, gae_lambda=0.95,
    clip_eps=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5, normalize_observations=True, normalize_rewards=True,
)  # fmt: skip


def _deterministic_act(algo, ts):
    """``act(obs, rng) -> action`` of rejax's evaluation: the actor's Gaussian mean clipped to
    the action box (the argmax for a discrete action), on normalised observations."""
    discrete = algo.discrete

    def act(obs, rng):
        if getattr(algo, "normalize_observations", False):
            obs = algo.normalize_obs(ts.obs_rms_state, obs)
        obs = jnp.expand_dims(obs, 0)
        if discrete:
            logits = algo.actor.apply(ts.actor_ts.params, obs, method=lambda m, o: m.action_logits(m.features(o)))
            return jnp.squeeze(jnp.argmax(logits, axis=-1))
        mean = algo.actor.apply(ts.actor_ts.params, obs, method=lambda m, o: m.action_mean(m.features(o)))
        low, high = algo.env.action_space(algo.env_params).low, algo.env.action_space(algo.env_params).high
        return jnp.squeeze(jnp.clip(mean, low, high), 0)

    return act


def train_ppo(env_id: str = "epcjax/ClutchM1-v0", out_dir=None, total_timesteps: int = 1_000_000,
              chunk_steps: int | None = None, seed: int = 0, env_kwargs: dict | None = None,
              eval_episodes: int = 8, hidden=(64, 64), activation: str = "tanh", progress: bool = True,
              fast_compile: bool = False, bootstrap_truncated: bool = True, **ppo_kw) -> dict:  # fmt: skip
    """Train PPO; returns ``{"policy", "log", "wall_s", "compile_s", ...}`` and, with
    ``out_dir``, writes ``log.csv``, ``checkpoint/`` (last), ``best/`` (best evaluation) and
    ``train.json``.

    ``total_timesteps``, ``num_envs``, ``num_steps`` and ``chunk_steps`` (default 8 PPO
    iterations) must be integers >= 1 (ValueError otherwise); ``chunk_steps`` is rounded down to
    a whole number (at least one) of iterations of ``num_envs * num_steps`` steps, and the run
    to a whole number of chunks (``meta["total_timesteps"]``). ``fast_compile`` compiles the
    chunk with XLA's backend optimisation reduced (`envs.jit.FAST_COMPILE_OPTIONS`; for short runs).
    ``bootstrap_truncated``: `training.timelimit_ppo.TimeLimitPPO` (True) or `rejax.PPO`
    (False: ``done = terminated | truncated`` ends every value target)."""
    cfg = dict(PPO_DEFAULTS)
    cfg.update(ppo_kw)
    check_int("total_timesteps", total_timesteps, 1)
    check_int("num_envs", cfg["num_envs"], 1)
    check_int("num_steps", cfg["num_steps"], 1)
    if chunk_steps is not None:
        check_int("chunk_steps", chunk_steps, 1)
    check_int("eval_episodes", eval_episodes, 0)

    from tqdm.auto import tqdm

    from .policy import from_rejax_ppo, save

    model = env_id.lower().split("clutch")[-1][:2] if "clutch" in env_id.lower() else env_id.lower()
    env_kwargs = train_config(model) if env_kwargs is None else dict(env_kwargs)
    run = build_ppo(env_id, env_kwargs, cfg, chunk_steps=chunk_steps, seed=seed, eval_episodes=eval_episodes,
                    hidden=hidden, activation=activation, fast_compile=fast_compile,
                    bootstrap_truncated=bootstrap_truncated)  # fmt: skip
    algo, train, chunk_steps = run.algo, run.train, run.chunk_steps
    n_chunks = int(np.ceil(total_timesteps / chunk_steps))  # >= 1: total_timesteps >= 1
    ts = run.init(seed)
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    log = []
    meta = {"algo": "ppo", "library": "rejax", "env_id": env_id, "env_kwargs": jsonable(env_kwargs), "seed": seed,
            "ppo": cfg, "bootstrap_truncated": bool(bootstrap_truncated), "hidden": list(hidden),
            "activation": activation, "total_timesteps": n_chunks * chunk_steps}  # fmt: skip
    best = -np.inf
    start = time.perf_counter()
    compile_s = None
    with tqdm(total=n_chunks * chunk_steps, desc=f"PPO {env_id}", unit="step", disable=not progress) as bar:
        for c in range(n_chunks):
            t0 = time.perf_counter()
            ts, ev = train(ts)
            ret = np.asarray(ev).reshape(-1)
            dt = time.perf_counter() - t0
            if compile_s is None:
                compile_s = dt
            row = {"chunk": c, "env_steps": (c + 1) * chunk_steps, "wall_s": time.perf_counter() - start,
                   "chunk_s": dt, "eval_return_mean": float(np.mean(ret)), "eval_return_std": float(np.std(ret))}  # fmt: skip
            log.append(row)
            bar.update(chunk_steps)
            bar.set_postfix(ret=f"{row['eval_return_mean']:.2f}")
            if out is not None:
                write_csv(out / "log.csv", log)
                pol = from_rejax_ppo(algo, ts)
                save(pol, out / "checkpoint", dict(meta, log=log))
                if row["eval_return_mean"] > best or (c == n_chunks - 1 and best == -np.inf):
                    best = row["eval_return_mean"]
                    save(pol, out / "best", dict(meta, log=log, best_chunk=c))
            if np.isfinite(row["eval_return_mean"]):
                best = max(best, row["eval_return_mean"])
    wall = time.perf_counter() - start
    policy = from_rejax_ppo(algo, ts)
    result = {"policy": policy, "log": log, "wall_s": wall, "compile_s": compile_s, "meta": meta,
              "final_return": log[-1]["eval_return_mean"], "best_return": best}  # fmt: skip
    if out is not None:
        (out / "train.json").write_text(dumps({k: v for k, v in result.items() if k != "policy"}, indent=2,
                                              default=str))  # fmt: skip
    return result


class PPORun(NamedTuple):
    """One PPO setup (`build_ppo`): the rejax algorithm, its jitted chunk ``train(ts) -> (ts,
    eval returns)`` of ``chunk_steps`` env steps, and ``init(seed) -> ts`` (strong dtypes,
    float64 running statistics, so that every chunk reuses one compilation)."""

    algo: Any
    train: Callable
    init: Callable
    chunk_steps: int


def build_ppo(env_id: str, env_kwargs: dict, cfg: dict, *, chunk_steps: int | None = None, seed: int = 0,
              eval_episodes: int = 8, hidden=(64, 64), activation: str = "tanh", fast_compile: bool = False,
              bootstrap_truncated: bool = True) -> PPORun:  # fmt: skip
    """The PPO of `train_ppo` on ``env_id`` with ``env_kwargs`` and the rejax settings ``cfg``
    (`PPO_DEFAULTS` keys), without running it. ``chunk_steps`` is rounded down to a whole number
    (at least one) of iterations of ``num_envs * num_steps`` (default 8 iterations). The chunk
    evaluates the deterministic policy on ``eval_episodes`` episodes of the training family
    (PRNG key 10000 + ``seed``, no length jitter; 0: none, NaN)."""
    from rejax import PPO
    from rejax.evaluate import evaluate

    from envs.gymnax_adapter import make_gymnax
    from envs.jit import jit

    from .timelimit_ppo import TimeLimitPPO

    it_steps = cfg["num_envs"] * cfg["num_steps"]
    # a whole number of PPO iterations per chunk (rounded down, at least one iteration)
    chunk_steps = max(it_steps, (8 * it_steps if chunk_steps is None else chunk_steps) // it_steps * it_steps)
    env, params = make_gymnax(env_id, **env_kwargs)
    max_steps = int(np.asarray(params.max_steps))
    eval_params = params.replace(length_jitter=0)
    algo_cls = TimeLimitPPO if bootstrap_truncated else PPO
    algo = algo_cls.create(env=env, env_params=params, total_timesteps=chunk_steps, eval_freq=chunk_steps,
                           skip_initial_evaluation=True, agent_kwargs={"hidden_layer_sizes": tuple(hidden),
                                                                       "activation": activation}, **cfg)  # fmt: skip
    eval_key = jax.random.PRNGKey(10_000 + seed)

    def eval_cb(a, ts, rng):
        if eval_episodes == 0:  # no evaluation (a smaller program: quicker to compile)
            return jnp.full((1,), jnp.nan)
        lengths, returns = evaluate(_deterministic_act(a, ts), eval_key, a.env, eval_params, eval_episodes, max_steps)
        return returns

    algo = algo.replace(eval_callback=eval_cb)
    train = jit(lambda ts: algo.train(train_state=ts), fast_compile=fast_compile)
    # jitted: the eager init (the vmapped env reset op by op) takes longer than compiling it
    init_jit = jit(algo.init_state, fast_compile=True)

    def init(seed_: int):
        return _float64_rms(_strong(init_jit(jax.random.PRNGKey(seed_))))

    return PPORun(algo, train, init, chunk_steps)


def _strong(tree):
    """``tree`` with strong dtypes (no weak types), so that a jitted chunk's output types equal
    its input types."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x)), tree)


def _float64_rms(ts):
    """rejax creates its running mean/variance states in float32; epcjax runs JAX in float64,
    where their updates come out float64 and the scan carry would change dtype: start them in
    float64."""
    f64 = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731  (rejax starts some of them as Python ints)
    for name in ("obs_rms_state", "rew_rms_state"):
        if hasattr(ts, name):
            ts = ts.replace(**{name: jax.tree_util.tree_map(f64, getattr(ts, name))})
    return ts

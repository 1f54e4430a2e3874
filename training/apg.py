"""Gradient-based policy optimisation through the differentiable plant (BPTT, like brax's APG).

A small `training.policy.MLPPolicy` (equinox pytree, tanh output a in [-1, 1]) drives a batch
of envs through `ClutchCore.transition`; the loss is the mean per-step cost

    J = mean_k [ -r_k + w_du (a_k - a_{k-1})^2 ]

over a window of ``horizon`` control intervals, differentiated by reverse mode through the
plant solves (``jax.value_and_grad`` through `plant_step`), and optax's Adam takes a step per
window. The env's R7 actuation count is piecewise constant in the action (zero gradient), so the
smooth surrogate w_du (a_k - a_{k-1})^2 stands in for it here (fewer, calmer valve commands);
the tracking and air terms are differentiated as they are.

Against exploding gradients (the plant is stiff on M1: friction slope ~5e5 1/s):

* **truncation**: each window starts from the (stop-gradient) state where the last one ended
  (truncated BPTT); episodes are reset at window boundaries;
* **global-norm clipping** of the gradient (``clip``, optax.clip_by_global_norm);
* **a smooth plant**: M2 (non-stiff, fixed-step RK4) or M1 with proportional valves
  (``pwm=False``) and 4 fixed Rodas5P steps per interval, whose step is a smooth function of
  the state and the action (`training.configs.env_config`); the on/off PWM of M0 and its 1 us
  rounding have no useful gradient.
* NaN/inf gradients (a failed solve) skip the update (counted in the log).

Policies trained on M2 (action ``"sigma"``) and M1 (action ``"flow"``) share one observation
layout and action meaning (a fraction of sigma_max(p) / sigma_min(p)), so both run unchanged on
M0's ``"flow"`` env (the dynamic decomposition with the measured valve characteristics).
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs.rewards import BAND, BAND_SETTLE, band_excess  # the env's band (BAND, BAND_SETTLE re-exported)

from epcjax.io import dumps

from .common import check_int, check_real, jsonable, write_csv
from .configs import env_config  # re-exported: the default env keywords, `training.apg.env_config`
from .policy import MLPPolicy, partition_weights, save


def band_cost(ref, t, x_pst, band: float = BAND, settle: float = BAND_SETTLE):
    """The BPTT band cost: `envs.rewards.band_excess` squared [-]."""
    return band_excess(ref, t, x_pst, band, settle) ** 2


def train_apg(model: str = "m2", out_dir=None, iterations: int = 200, batch: int = 32, horizon: int = 50,
              episode_steps: int = 300, lr: float = 1e-3, clip: float = 1.0, w_du: float = 0.5, hidden=(64, 64),
              seed: int = 0, eval_every: int = 20, eval_episodes: int = 8, progress: bool = True,
              env_kwargs: dict | None = None, residual: str | None = None, residual_scale: float = 0.5,
              residual_mode: str = "action", w_residual: float = 0.0, residual_causal: bool = False,
              residual_preview_keep: int | None = None, w_act_smooth: float = 0.0, act_eps: float = 0.01,
              w_band: float = 0.0, band: float = BAND, band_settle: float = BAND_SETTLE,
              fast_compile: bool = False) -> dict:  # fmt: skip
    """Train by BPTT; returns ``{"policy", "log", "wall_s", "compile_s", ...}`` and, with
    ``out_dir``, writes ``log.csv``, ``checkpoint/``, ``best/`` and ``train.json``.

    ``env_kwargs``: the env keywords of `envs.gym_env.build` (default `env_config(model)`);
    ``episode_steps`` must be a multiple of ``horizon`` (ValueError, as for every argument out
    of range, before anything compiles).

    ``residual``: a Table 5.1 SMC tuning (e.g. ``"SMC3"``): train a `training.residual`
    correction on top of that SMC (starting from an exact zero correction) instead of a policy
    from scratch, on its action, on its reference, as a reference gain or a gain with a gate on
    the SMC's action (``residual_mode`` "action", "reference", "gain", "gain-gate");
    ``residual_scale`` bounds the correction (action units / X100) and ``w_residual`` adds
    w_residual * mlp(obs)^2 per step to the cost (a correction only where it pays);
    ``residual_causal`` hides the future reference from the correction, ``residual_preview_keep``
    shows it only the first that many preview samples. ``w_act_smooth`` adds
    ``w_act_smooth * a^2 / (a^2 + act_eps^2)`` per step and action component: a smooth count of
    the intervals with a nonzero command (on M0 nearly every such interval opens a valve: the
    dynamic decomposition's dead band is 1 % of the small valve, ~0.002 in action units), the
    R7 term that the piecewise-constant env count cannot give a gradient. ``w_band`` adds
    ``w_band * max(|e| - band, 0)^2`` per step (e = (x_ref - x_pst)/X100) wherever the reference
    has not jumped within the last ``band_settle`` seconds (`band_cost`): the +/-5 % band that
    Section 5.6's T_k and the step times require the piston to enter and keep, which the
    |e| reward alone trades for anticipating the next jump. ``fast_compile``
    compiles the update and the evaluation with XLA's backend optimisation reduced
    (`envs.jit.FAST_COMPILE_OPTIONS`: a shorter compile, slower updates; for short runs)."""
    from tqdm.auto import tqdm

    from envs.gym_env import build

    from .evaluate import ObsPolicy, eval_return

    check_int("iterations", iterations, 0)
    check_int("batch", batch, 1)
    check_int("horizon", horizon, 1)
    check_int("episode_steps", episode_steps, 1)
    check_int("eval_every", eval_every, 1)
    check_int("eval_episodes", eval_episodes, 1)
    check_real("lr", lr, positive=True)
    check_real("clip", clip, positive=True)
    check_real("w_du", w_du, positive=False)
    check_real("w_residual", w_residual, positive=False)
    check_real("w_act_smooth", w_act_smooth, positive=False)
    check_real("act_eps", act_eps, positive=True)
    check_real("w_band", w_band, positive=False)
    check_real("band", band, positive=True)
    check_real("band_settle", band_settle, positive=True)
    if episode_steps % horizon:
        raise ValueError(f"episode_steps ({episode_steps}) must be a multiple of horizon ({horizon})")
    kw = env_config(model) if env_kwargs is None else dict(env_kwargs)
    core, params = build(model, episode_steps=episode_steps, **kw)
    key = jax.random.PRNGKey(seed)
    key, k_pol, k_env = jax.random.split(key, 3)
    if residual is None:
        policy = MLPPolicy.init(k_pol, core.obs_dim, core.action_dim, hidden=hidden, squash="tanh")
    else:
        from . import residual as R

        # an unknown mode gets 1 output here and is rejected by R.make
        n_out = R.N_OUTPUTS.get(residual_mode, 1)
        mlp = MLPPolicy.init(k_pol, core.obs_dim, n_out, hidden=hidden, squash="tanh")
        policy = R.make(core, params, R.zero_output(mlp), base=residual, scale=residual_scale, mode=residual_mode,
                        causal=residual_causal, preview_keep=residual_preview_keep)
    # only the MLP's weights and biases are trained (the observation normalisation and the
    # residual's baseline stay fixed)
    mlp_of = (lambda p: p.mlp) if residual is not None else (lambda p: p)  # noqa: E731
    train_p, static_p = partition_weights(policy, mlp_of)

    def act(pol, obs, state):
        return pol(None, obs, state) if residual is not None else pol(obs)
    opt = optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))
    opt_state = opt.init(train_p)
    reset_b = jax.vmap(core.reset, in_axes=(0, None))
    trans_b = jax.vmap(core.transition, in_axes=(0, 0, 0, None))

    def window_loss(tp, states, a_prev, key):
        pol = eqx.combine(tp, static_p)

        def body(c, k):
            st, ap = c
            a = jax.vmap(lambda o, s: act(pol, o, s))(st.obs, st)
            obs, st2, r, te, tr, info = trans_b(jax.random.split(k, batch), st, a, params)
            cost = -r + w_du * jnp.sum((a - ap) ** 2, axis=-1)
            if w_act_smooth > 0:  # a smooth count of the intervals with a nonzero valve command
                cost = cost + w_act_smooth * jnp.sum(a**2 / (a**2 + act_eps**2), axis=-1)
            if residual is not None and w_residual > 0:
                cost = cost + w_residual * jnp.sum(jax.vmap(pol.correction)(st.obs) ** 2, axis=-1)
            if w_band > 0:
                cost = cost + w_band * jax.vmap(band_cost, in_axes=(0, 0, 0, None, None))(
                    st.ref, info["t"], info["x_pst"], band, band_settle)
            return (st2, a), cost

        (st_f, a_f), costs = jax.lax.scan(body, (states, a_prev), jax.random.split(key, horizon))
        return jnp.mean(costs), (st_f, a_f, jnp.sum(costs, axis=0))

    from envs.jit import jit

    @functools.partial(jit, fast_compile=fast_compile)
    def update(tp, opt_state, states, a_prev, key):
        k_loss, k_reset = jax.random.split(key)
        (loss, (st_f, a_f, ep_cost)), g = eqx.filter_value_and_grad(window_loss, has_aux=True)(tp, states, a_prev, k_loss)
        gnorm = optax.tree.norm(g)
        ok = jnp.isfinite(gnorm)
        g = jax.tree_util.tree_map(lambda x: jnp.where(ok, x, 0.0), g)
        upd, new_opt = opt.update(g, opt_state, tp)
        tp_new = eqx.apply_updates(tp, upd)
        tp_new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), tp_new, tp)
        new_opt = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new_opt, opt_state)
        st_f = jax.lax.stop_gradient(st_f)
        done = st_f.k >= st_f.horizon
        _, st_r = reset_b(jax.random.split(k_reset, batch), params)
        sel = lambda a, b: jnp.where(done.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
        st_n = jax.tree_util.tree_map(sel, st_r, st_f)
        a_n = jnp.where(done[:, None], 0.0, jax.lax.stop_gradient(a_f))
        return tp_new, new_opt, st_n, a_n, loss, gnorm, ok

    _, states = jit(reset_b, fast_compile=fast_compile)(jax.random.split(k_env, batch), params)
    a_prev = jnp.zeros((batch, core.action_dim))
    eval_params = params
    eval_keys = jax.random.split(jax.random.PRNGKey(10_000 + seed), eval_episodes)
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    meta = {"algo": "apg", "model": model, "env_id": f"epcjax/Clutch{model.upper()}-v0", "env_kwargs": jsonable(kw),
            "iterations": iterations, "batch": batch, "horizon": horizon, "episode_steps": episode_steps, "lr": lr,
            "clip": clip, "w_du": w_du, "w_act_smooth": w_act_smooth, "act_eps": act_eps, "w_band": w_band,
            "band": band, "band_settle": band_settle, "hidden": list(hidden),
            "seed": seed, "fast_compile": bool(fast_compile)}  # fmt: skip
    if residual is not None:
        meta.update(residual=residual, residual_scale=float(residual_scale), residual_mode=residual_mode,
                    w_residual=float(w_residual), residual_causal=bool(residual_causal),
                    residual_preview_keep=residual_preview_keep,
                    privileged="true state (SMC part)")
    log = []
    best, best_pol = -np.inf, None
    start = time.perf_counter()
    compile_s = None
    skipped = 0

    def evaluate_now(it):
        pol = eqx.combine(train_p, static_p)
        ret = eval_return(core, eval_params, pol if residual is not None else ObsPolicy(pol), eval_keys,
                          fast_compile=fast_compile)
        return float(np.mean(ret)), float(np.std(ret)), pol

    m, s_, pol0 = evaluate_now(0)
    log.append({"iteration": 0, "env_steps": 0, "wall_s": 0.0, "loss": float("nan"), "grad_norm": float("nan"),
                "eval_return_mean": m, "eval_return_std": s_, "skipped": 0})  # fmt: skip
    best, best_pol = m, pol0
    with tqdm(total=iterations, desc=f"APG {model.upper()}", unit="it", disable=not progress) as bar:
        for it in range(1, iterations + 1):
            key, sub = jax.random.split(key)
            t0 = time.perf_counter()
            train_p, opt_state, states, a_prev, loss, gnorm, ok = update(train_p, opt_state, states, a_prev, sub)
            loss = float(loss)
            if compile_s is None:
                compile_s = time.perf_counter() - t0
            skipped += int(not bool(ok))
            row = {"iteration": it, "env_steps": it * batch * horizon, "wall_s": time.perf_counter() - start,
                   "loss": loss, "grad_norm": float(gnorm), "eval_return_mean": float("nan"),
                   "eval_return_std": float("nan"), "skipped": skipped}  # fmt: skip
            if it % eval_every == 0 or it == iterations:
                m, s_, pol = evaluate_now(it)
                row.update(eval_return_mean=m, eval_return_std=s_)
                if m > best:
                    best, best_pol = m, pol
                    if out is not None:
                        save(mlp_of(pol), out / "best", dict(meta, best_iteration=it, best_return=m))
            log.append(row)
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.3f}", g=f"{float(gnorm):.2g}")
            if out is not None and (it % eval_every == 0 or it == iterations):
                write_csv(out / "log.csv", log)
                save(mlp_of(eqx.combine(train_p, static_p)), out / "checkpoint", dict(meta, iteration=it))
    wall = time.perf_counter() - start
    policy = eqx.combine(train_p, static_p)
    evals = [r["eval_return_mean"] for r in log if np.isfinite(r["eval_return_mean"])]
    result = {"policy": policy, "best_policy": best_pol, "log": log, "wall_s": wall, "compile_s": compile_s,
              "meta": meta, "initial_return": evals[0], "final_return": evals[-1], "best_return": best,
              "skipped_updates": skipped}  # fmt: skip
    if out is not None:
        (out / "train.json").write_text(dumps({k: v for k, v in result.items() if "policy" not in k}, indent=2,
                                              default=str))  # fmt: skip
    return result


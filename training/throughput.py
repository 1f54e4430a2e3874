"""Env steps per second of the clutch envs: single `ClutchEnv` (gymnasium API, numpy in and
out) and the vmapped core (``jit(vmap(lax.scan(step)))``, batch 1 .. 4096), per id and setting.

``python -m training.throughput [--quick] [--out bench/results/rl]`` writes
``throughput.json`` and ``throughput.md``. Random actions (uniform in the action box), the
random reference family, auto-reset inside the scan. The machine is shared: medians of
``repeats`` timed runs after one compile-and-warm-up run; compile times reported separately.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from epcjax.io import dumps

# (label, model, env keywords or "train" (`training.configs.train_config`), batch sizes, scan length)
SETTINGS = [
    ("M2 sigma, RK4 (training; the registered default)", "m2", dict(action="sigma", integrator="rk4"), (1, 16, 256, 4096), 100),
    ("M2 sigma, Tsit5 adaptive", "m2", dict(action="sigma", integrator="adaptive"), (1, 256, 4096), 50),
    ("M1 flow, proportional, Rodas5P 4 fixed steps (PPO training)", "m1", "train", (1, 16, 256, 4096), 50),
    ("M1 duty PWM, Rodas5P adaptive (registered default)", "m1", dict(action="duty"), (1, 256, 1024), 20),
    ("M0 duty PWM, split scheme (registered default)", "m0", dict(action="duty"), (1, 64, 256), 10),
    ("M0 duty PWM, Rodas5P adaptive (monolithic)", "m0", dict(action="duty", integrator="adaptive"), (1, 64, 256), 10),
]


def _kw(model, kw):
    """The env keywords of a `SETTINGS` row (a new dict)."""
    if kw == "train":
        from .configs import train_config

        return train_config(model)
    return dict(kw)


def single_env_rate(model: str, kw: dict, n: int = 200, repeats: int = 3) -> dict:
    """Steps per second of one `ClutchEnv` (gymnasium API) over ``n`` random-action steps: the
    median (``steps_per_s``) and ``all`` of ``repeats`` runs, and ``compile_s``, the first
    step's time [s]."""
    from envs.gym_env import ClutchEnv

    env = ClutchEnv(model=model, **kw)
    env.reset(seed=0)
    env.action_space.seed(0)
    t0 = time.perf_counter()
    env.step(env.action_space.sample())
    compile_s = time.perf_counter() - t0
    rates = []
    for r in range(repeats):
        env.reset(seed=r)
        t0 = time.perf_counter()
        for _ in range(n):
            _, _, te, tr, _ = env.step(env.action_space.sample())
            if te or tr:
                env.reset()
        rates.append(n / (time.perf_counter() - t0))
    return {"steps_per_s": float(np.median(rates)), "all": rates, "compile_s": compile_s}


def vector_rate(model: str, kw: dict, batch: int, length: int, repeats: int = 3) -> dict:
    """Env steps per second of ``jit(vmap(lax.scan(core.step)))`` on ``batch`` envs, ``length``
    random-action steps per call: the median (``steps_per_s``) and ``all`` of ``repeats`` calls
    after a first call whose time (compilation included) is ``first_call_s`` [s]; ``finite``:
    the last call's returns are all finite."""
    import jax
    import jax.numpy as jnp

    from envs.jit import jit
    from envs.gym_env import build

    core, params = build(model, **kw)
    low, high = jnp.asarray(core.action_low), jnp.asarray(core.action_high)

    def act(k):
        if core.action.is_discrete:
            return jax.random.randint(k, (), 0, core.n_discrete)
        return jax.random.uniform(k, low.shape, minval=low, maxval=high)

    def run(keys, states):
        def one(key, state):
            def body(c, k):
                st = c
                ka, ks = jax.random.split(k)
                _, st, r, *_ = core.step(ks, st, act(ka), params)
                return st, r

            st, rs = jax.lax.scan(body, state, jax.random.split(key, length))
            return st, jnp.sum(rs)

        return jax.vmap(one)(keys, states)

    reset = jit(jax.vmap(core.reset, in_axes=(0, None)))
    fn = jit(run)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    _, states = reset(keys, params)
    t0 = time.perf_counter()
    states, ret = fn(keys, states)
    jax.block_until_ready(ret)
    compile_s = time.perf_counter() - t0
    rates = []
    for r in range(repeats):
        keys = jax.random.split(jax.random.PRNGKey(r + 1), batch)
        t0 = time.perf_counter()
        states, ret = fn(keys, states)
        jax.block_until_ready(ret)
        rates.append(batch * length / (time.perf_counter() - t0))
    return {"batch": batch, "scan_length": length, "steps_per_s": float(np.median(rates)), "all": rates,
            "first_call_s": compile_s, "finite": bool(np.all(np.isfinite(np.asarray(ret))))}  # fmt: skip


def fixed_step_accuracy(n_steps: int = 100, n_envs: int = 4) -> dict:
    """The PPO training env of M1 (proportional valves, 4 fixed Rodas5P steps per interval)
    against the same env with the adaptive Rodas5P at rtol = atol = 1e-8: the same random
    actions and references, max |x_pst difference| over ``n_steps`` intervals [m]."""
    import jax
    import jax.numpy as jnp

    from envs.jit import jit
    from envs.gym_env import build
    from epcjax.solvers import SolverConfig

    from .configs import train_config

    kw = train_config("m1")
    kw.pop("length_jitter", None)
    out = {}
    xs = {}
    for name, cfg in (("fixed", kw.get("config")), ("adaptive_1e-8", SolverConfig(rtol=1e-8, atol=1e-8, dt0=1e-6,
                                                                                 max_steps=16384))):  # fmt: skip
        k2 = dict(kw)
        if cfg is not None:
            k2["config"] = cfg
        core, params = build("m1", episode_steps=n_steps + 1, **k2)

        def run(key):
            _, st = core.reset(key, params)

            def body(st, k):
                a = jax.random.uniform(k, (1,), minval=-1.0, maxval=1.0)
                _, st, r, te, tr, info = core.transition(k, st, a, params)
                return st, info["x_pst"]

            return jax.lax.scan(body, st, jax.random.split(key, n_steps))[1]

        xs[name] = np.asarray(jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(7), n_envs)))
    d = np.abs(xs["fixed"] - xs["adaptive_1e-8"])
    out = {"max_abs_dx_m": float(d.max()), "median_abs_dx_m": float(np.median(d)), "n_steps": n_steps,
           "n_envs": n_envs, "fixed_config": repr(kw.get("config"))}  # fmt: skip
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small batches only")
    ap.add_argument("--out", default="bench/results/rl")
    args = ap.parse_args(argv)
    import jax

    import epcjax  # noqa: F401

    results = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                           "jax": jax.__version__, "backend": jax.default_backend(),
                           "cpu_count": os.cpu_count(), "note": "medians of 3 timed runs"}, "settings": []}  # fmt: skip
    print("fixed-step accuracy", flush=True)
    results["m1_fixed_step_accuracy"] = fixed_step_accuracy()
    print(results["m1_fixed_step_accuracy"], flush=True)
    for label, model, kw, batches, length in SETTINGS:
        kw = _kw(model, kw)
        if args.quick:
            batches = batches[:2]
        row = {"label": label, "model": model, "env_kwargs": {k: repr(v) for k, v in kw.items()}}
        print(label, flush=True)
        row["single_env"] = single_env_rate(model, kw, n=100 if model == "m0" else 200)
        print("  single", row["single_env"]["steps_per_s"], flush=True)
        row["vector"] = []
        for b in batches:
            v = vector_rate(model, kw, b, length)
            row["vector"].append(v)
            print("  batch", b, v["steps_per_s"], flush=True)
        results["settings"].append(row)
        _write(results, Path(args.out))
    return 0


def _write(results: dict, out: Path) -> None:
    """Write ``throughput.json`` and ``throughput.md`` of ``results`` to ``out`` (created)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "throughput.json").write_text(dumps(results, indent=2))
    lines = ["# Env steps per second (5 ms control intervals)", "",
             f"Machine: {results['machine']['platform']}, JAX {results['machine']['jax']} "
             f"({results['machine']['backend']}, {results['machine']['cpu_count']} CPU cores); "
             f"{results['machine']['note']}.", "",
             "`python -m training.throughput`: single = `ClutchEnv.step` through the gymnasium API (numpy, one "
             "jitted call per step); batch B = `jit(vmap(lax.scan(core.step)))` with auto-reset.", "",
             "| setting | single env | " + " | ".join(["batch B: steps/s"]) + " | compile (single / largest batch) [s] |",
             "|---|---|---|---|"]  # fmt: skip
    for r in results["settings"]:
        vec = ", ".join(f"B={v['batch']}: {v['steps_per_s']:,.0f}" for v in r["vector"])
        comp = f"{r['single_env']['compile_s']:.0f} / {r['vector'][-1]['first_call_s']:.0f}" if r["vector"] else ""
        lines.append(f"| {r['label']} | {r['single_env']['steps_per_s']:,.0f} | {vec} | {comp} |")
    acc = results.get("m1_fixed_step_accuracy")
    if acc:
        lines += ["", f"M1 PPO training env (4 fixed Rodas5P steps per 5 ms) vs adaptive Rodas5P at 1e-8, random "
                  f"actions, {acc['n_envs']} x {acc['n_steps']} intervals: max |dx_pst| = {1e6 * acc['max_abs_dx_m']:.2f} um, "
                  f"median {1e6 * acc['median_abs_dx_m']:.3f} um (X100 = 10 mm)."]
    (out / "throughput.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())

"""Batch throughput: runs per second versus batch size, vmapped epcjax against a CVODES loop,
at matched accuracy; and env-like 5 ms plant steps with the fixed-step scheme.

    python bench/throughput.py [--batches 1 16 256 4096] [--models m2 m1 m0]

Each batch member runs the `clutching` scenario with the six `peers.SENS_PARAMS` perturbed by
up to +-10 % (uniform, seed 0), 1401 output points. epcjax: one ``jax.jit(jax.vmap(solve))``
per batch size, at the loosest tolerance at which its nominal run is as accurate as CVODES at
rtol 1e-6 (`_wp.matched_tolerance`); CVODES: a Python loop over the same parameter sets
(16 of them; runs per second do not depend on the loop length). M0 stops at batch 256 (the
target's size; 4096 M0 runs would take minutes per measurement on this machine).

Env-like: ``B`` lanes (default 1024) of the plant integrated over 100 control steps of 5 ms
under random held duties (IC1-consistent), ``lax.scan`` over the control steps inside one jit,
with the fixed-step Rodas5P scheme (``SolverConfig(fixed_steps=N)``; M1/M2, and M0 with epcjax's
guard lifted to show why it is refused there) and, for the error check, the adaptive solve at
rtol 1e-8 on 8 lanes. Plant steps per second (the env's ceiling: an env
step is one plant step plus the observation and reward).

Writes bench/results/throughput.json and .md.
"""

from __future__ import annotations

import argparse
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import _wp
import epcjax
import peers
from _common import machine, write

LABEL = {"m0": "epcjax rodas5p", "m1": "epcjax rodas5p", "m2": "diffrax tsit5"}
ALT = {"m2": "epcjax rodas5p"}


def lambdas(batch: int, seed: int = 0) -> np.ndarray:
    nominal = np.array([peers.NOMINAL[k] for k in peers.SENS_PARAMS])
    rng = np.random.default_rng(seed)
    return nominal * (1.0 + 0.1 * rng.uniform(-1.0, 1.0, (batch, len(nominal))))


def member_solve(model_name: str, cfg: epcjax.SolverConfig):
    """``one(lam) -> (y on the output grid, result code, solver steps)``: the `clutching` run of
    ``model_name`` with the `peers.SENS_PARAMS` set to ``lam`` (not jitted)."""
    model = epcjax.make_model(model_name)
    setup = epcjax.get_scenario("clutching").setup(model_name)

    def one(lam):
        p = epcjax.params.replace(model.params, **dict(zip(peers.SENS_PARAMS, lam)))
        m = eqx.tree_at(lambda mm: mm.params, model, p)
        tr = epcjax.solve(m, setup.inputs, setup.y0, setup.t1, n_save=peers.N_SAVE, config=cfg, throw=False)
        return tr.y, tr.result_code, tr.num_steps

    return one


def batched_runner(model_name: str, label: str, tol: float):
    return jax.jit(jax.vmap(member_solve(model_name, _wp.config(label, tol))))


def epcjax_batch(model_name: str, label: str, tol: float, batch: int, budget: float) -> dict:
    run = batched_runner(model_name, label, tol)
    lams = jnp.asarray(lambdas(batch))
    m = _wp.measure(lambda: jax.block_until_ready(run(lams)), repeats=3, budget_s=budget)
    y, code, steps = m["out"]
    first, med, walls = m["first_s"], m["median_s"], m["walls"]
    return dict(batch=batch, first_s=first, median_s=med, walls=walls, runs_per_s=batch / med,
                failures=int(np.sum(np.asarray(code) != 0)), max_steps=int(np.max(steps)))  # fmt: skip


def cvodes_loop(model_name: str, n: int = 16, rounds: int = 3) -> dict:
    p = peers.CasadiPeer(model_name, rtol=1e-6, atol=1e-6, sens=peers.SENS_PARAMS)
    lams = lambdas(n)
    p.solve(lam=lams[0])
    walls = []
    for _ in range(rounds):
        t = time.perf_counter()
        for lam in lams:
            p.solve(lam=lam)
        walls.append(time.perf_counter() - t)
    med = float(np.median(walls))
    return dict(loop_length=n, median_s=med, walls=walls, runs_per_s=n / med)


# ----------------------------------------------------------------------------------------------
# env-like: 5 ms plant steps, fixed-step scheme
# ----------------------------------------------------------------------------------------------

TS = 5e-3


def random_duties(key, shape):
    """IC1-consistent on/off duties: each control step fills, exhausts or holds."""
    mode = jax.random.randint(key, shape, 0, 3)
    k2 = jax.random.split(key)[0]
    which = jax.random.bernoulli(k2, 0.5, shape + (2,)).astype(float)
    which = which.at[..., 0].set(jnp.maximum(which[..., 0], 1.0 - which[..., 1]))
    fill = jnp.concatenate([which, jnp.zeros(shape + (2,))], -1)
    exhaust = jnp.concatenate([jnp.zeros(shape + (2,)), which], -1)
    return jnp.where((mode == 1)[..., None], fill, jnp.where((mode == 2)[..., None], exhaust, 0.0))


def plant_rollout(model_name: str, cfg: epcjax.SolverConfig, n_steps: int):
    model = epcjax.make_model(model_name)
    y0 = jnp.asarray(epcjax.get_scenario("clutching").setup(model_name).y0)

    def lane(duties):
        def step(carry, md):
            y, t = carry
            u = epcjax.DutySchedule.constant(md, allow_ic1=True)
            tr = epcjax.solve(model, u, y, t + TS, t0=t, n_save=2, config=cfg, throw=False)
            return (tr.y_final, t + TS), (tr.y_final, tr.result_code)

        _, (ys, codes) = jax.lax.scan(step, (y0, jnp.asarray(0.0)), duties)
        return ys, codes

    return jax.jit(jax.vmap(lane)), n_steps


def env_like(model_name: str, batch: int, n_steps: int, substeps, check_lanes: int = 8, adaptive=(1e-6,)) -> dict:
    duties = random_duties(jax.random.PRNGKey(1), (batch, n_steps))
    scale = np.asarray(epcjax.make_model(model_name).state_scale)
    ref_run, _ = plant_rollout(model_name, epcjax.SolverConfig(solver="rodas5p", rtol=1e-8, atol=1e-8), n_steps)
    ref, _ = ref_run(duties[:check_lanes])
    ref = np.asarray(ref)
    rows = []
    cases = [("fixed", n, epcjax.SolverConfig(solver="rodas5p", fixed_steps=n)) for n in substeps]
    cases += [("adaptive", tol, epcjax.SolverConfig(solver="rodas5p", rtol=tol, atol=tol, max_steps=4096)) for tol in adaptive]
    for kind, n, cfg in cases:
        run, _ = plant_rollout(model_name, cfg, n_steps)
        m = _wp.measure(lambda: jax.block_until_ready(run(duties)), repeats=3, budget_s=float("inf"))
        ys, codes = m["out"]
        first, med = m["first_s"], m["median_s"]
        d = (np.asarray(ys)[:check_lanes] - ref) / scale
        rows.append(dict(scheme=kind, substeps=n if kind == "fixed" else None, rtol=n if kind == "adaptive" else None, first_s=first, median_s=med, plant_steps_per_s=batch * n_steps / med,
                         max_scaled_error=float(np.nanmax(np.abs(d))), rms_scaled_error=float(np.sqrt(np.nanmean(d**2))),
                         failures=int(np.sum(np.asarray(codes) != 0))))  # fmt: skip
        print(f"env-like {model_name} B={batch} {kind} {n}: {rows[-1]['plant_steps_per_s']:.3g} plant steps/s, "
              f"max err {rows[-1]['max_scaled_error']:.2e}, failures {rows[-1]['failures']}", flush=True)  # fmt: skip
    return dict(batch=batch, control_steps=n_steps, Ts=TS, rows=rows)


def env_throughput(model_name: str, batch: int, n_steps: int, **core_kw) -> dict:
    """Env steps per second of the vectorised functional env (envs/core.py): ``jax.vmap``
    of ``ClutchCore.step`` over ``batch`` envs, ``lax.scan`` over ``n_steps`` steps with uniform
    random actions, one jit."""
    import sys as _sys
    from pathlib import Path as _Path

    _sys.path.insert(0, str(_Path(__file__).resolve().parents[1]))
    from envs.core import ClutchCore

    core = ClutchCore(model=model_name, **core_kw)
    params = core.default_params()
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    _, state0 = jax.vmap(core.reset, in_axes=(0, None))(keys, params)
    lo, hi = jnp.asarray(core.action_low), jnp.asarray(core.action_high)

    @jax.jit
    def rollout(state, key):
        def body(st, k):
            ka, ks = jax.random.split(k)
            a = lo + (hi - lo) * jax.random.uniform(ka, (batch, core.action_dim))
            _, st, r, term, trunc, info = jax.vmap(core.step, in_axes=(0, 0, 0, None))(jax.random.split(ks, batch), st, a, params)
            return st, (r, trunc)

        return jax.lax.scan(body, state, jax.random.split(key, n_steps))

    t = time.perf_counter()
    st, (r, trunc) = jax.block_until_ready(rollout(state0, jax.random.PRNGKey(1)))
    first = time.perf_counter() - t
    walls = []
    for k in range(2):
        t = time.perf_counter()
        st, (r, trunc) = jax.block_until_ready(rollout(st, jax.random.PRNGKey(2 + k)))
        walls.append(time.perf_counter() - t)
    med = float(np.median(walls))
    return dict(model=model_name, core=dict(core_kw), batch=batch, steps=n_steps, first_s=first, median_s=med,
                env_steps_per_s=batch * n_steps / med, truncated=int(np.sum(np.asarray(trunc))))  # fmt: skip


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--models", nargs="+", default=["m2", "m1", "m0"])
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 16, 256, 4096])
    ap.add_argument("--m0-max-batch", type=int, default=256)
    ap.add_argument("--budget", type=float, default=60.0)
    ap.add_argument("--env-batch", type=int, default=1024)
    ap.add_argument("--env-steps", type=int, default=100)
    ap.add_argument("--m0-env-batch", type=int, default=16)
    ap.add_argument("--m0-env-steps", type=int, default=10)
    ap.add_argument("--gym-steps", type=int, default=20, help="env steps per rollout of the real env (envs/core.py)")
    ap.add_argument("--gym-m0-steps", type=int, default=4)
    ap.add_argument("--env-only", action="store_true", help="re-measure only the vectorised env into the existing results")
    args = ap.parse_args(argv)
    if args.env_only:
        return env_only(args)
    payload = {"machine": machine(), "scenario": "clutching", "perturbation": "+-10 % uniform on " + ", ".join(peers.SENS_PARAMS),
               "models": {}, "env_like": {}}  # fmt: skip
    lines = [f"Throughput, `clutching`, parameters perturbed; {payload['machine']['cpu']}, {payload['machine']['cores']} "
             f"cores (shared), load {payload['machine']['load_avg_1min']}, {payload['machine']['date']}.", ""]  # fmt: skip
    for model in args.models:
        cv_err = _wp.cvodes_error(model, 1e-6)
        entry = {"cvodes_error_at_1e-6": cv_err, "cvodes_loop": cvodes_loop(model), "epcjax": {}}
        for label in [LABEL[model]] + ([ALT[model]] if model in ALT else []):
            tol, err = _wp.matched_tolerance(model, label, cv_err)
            rows = []
            for b in args.batches:
                if model == "m0" and b > args.m0_max_batch:
                    continue
                r = epcjax_batch(model, label, tol, b, args.budget)
                r["ratio_to_cvodes_loop"] = r["runs_per_s"] / entry["cvodes_loop"]["runs_per_s"]
                rows.append(r)
                print(f"{model} {label} @{tol:g} batch {b}: {r['runs_per_s']:.3g} runs/s "
                      f"({r['ratio_to_cvodes_loop']:.2f}x CVODES loop)", flush=True)  # fmt: skip
            entry["epcjax"][label] = {"tol": tol, "nominal_error": err, "rows": rows}
        payload["models"][model] = entry
        cv = entry["cvodes_loop"]
        lines += [f"### {model.upper()}: CVODES loop (rtol 1e-6, error {cv_err:.2e}): {cv['runs_per_s']:.3g} runs/s", "",
                  "| epcjax | tol (error) | batch | runs/s | x CVODES loop | first call [s] |", "|---|---|---|---|---|---|"]  # fmt: skip
        for label, e in entry["epcjax"].items():
            for r in e["rows"]:
                lines.append(f"| {label} | {e['tol']:g} ({e['nominal_error']:.1e}) | {r['batch']} | {r['runs_per_s']:.3g} | "
                             f"{r['ratio_to_cvodes_loop']:.2f} | {r['first_s']:.1f} |")  # fmt: skip
        lines.append("")
    for model, subs in (("m2", (1, 2, 4)), ("m1", (2, 4)), ("m0", (16, 64))):
        if model not in args.models:
            continue
        if model == "m0":
            # epcjax refuses fixed steps on M0 (M0.fixed_steps_safe is False); lifted here only to
            # measure why: the fixed Rosenbrock steps diverge on its valve contacts
            from epcjax.models import M0

            saved, M0.fixed_steps_safe = M0.fixed_steps_safe, True
            try:
                e = env_like(model, args.m0_env_batch, args.m0_env_steps, subs)
            finally:
                M0.fixed_steps_safe = saved
            e["note"] = "fixed steps are refused for M0 by epcjax (ValueError); measured with the guard lifted"
        else:
            e = env_like(model, args.env_batch, args.env_steps, subs)
        payload["env_like"][model] = e
        lines += [f"### env-like {model.upper()}: {e['batch']} lanes x {e['control_steps']} control steps of 5 ms (random held duties)", "",
                  *([f"({e['note']}.)", ""] if "note" in e else []),
                  "| scheme | plant steps/s | max / RMS scaled error vs adaptive 1e-8 | failed lane-steps |", "|---|---|---|---|"]  # fmt: skip
        for r in e["rows"]:
            what = f"fixed, {r['substeps']} Rodas5P steps / 5 ms" if r["scheme"] == "fixed" else f"adaptive Rodas5P, rtol {r['rtol']:g}"
            lines.append(f"| {what} | {r['plant_steps_per_s']:.3g} | {r['max_scaled_error']:.1e} / "
                         f"{r['rms_scaled_error']:.1e} | {r['failures']} |")  # fmt: skip
        lines.append("")
    lines += env_section(payload, args)
    write("throughput", payload, "\n".join(lines) + "\n")
    return payload


def env_section(payload: dict, args) -> list[str]:
    """Measure the vectorised env into ``payload["env"]``; its Markdown lines."""
    lines = []
    payload["env"] = []
    # M2: the registered default (RK4) beside the adaptive Tsit5; M0: the default split scheme
    # beside the monolithic adaptive solve
    for model, kw, n in (("m2", {"action": "sigma"}, args.gym_steps), ("m2", {"action": "sigma", "integrator": "adaptive"}, args.gym_steps),
                         ("m0", {}, args.gym_m0_steps), ("m0", {"integrator": "adaptive"}, args.gym_m0_steps)):  # fmt: skip
        if model not in args.models:
            continue
        try:
            e = env_throughput(model, args.env_batch, n, **kw)
        except Exception as exc:  # the env is another issue's code: report, do not fail
            e = dict(model=model, core=kw, error=str(exc)[:300])
        payload["env"].append(e)
        print("env", e, flush=True)
    if payload["env"]:
        lines += ["### Vectorised env (envs/core.py `ClutchCore.step`, vmapped, scan over steps)", "",
                  "| env | batch | env steps/s | truncated (solver failures) |", "|---|---|---|---|"]  # fmt: skip
        for e in payload["env"]:
            name = f"Clutch{e['model'].upper()}-v0 {e['core'] or ''}"
            if "error" in e:
                lines.append(f"| {name} | - | failed: {e['error'][:80]} | |")
            else:
                lines.append(f"| {name} | {e['batch']} | {e['env_steps_per_s']:.3g} | {e['truncated']} |")
        lines.append("")
    return lines


def env_only(args) -> dict:
    """``--env-only``: re-measure the vectorised env into the existing throughput.json/.md."""
    import json

    from _common import RESULTS

    payload = json.loads((RESULTS / "throughput.json").read_text())
    md = (RESULTS / "throughput.md").read_text()
    md = md.split("### Vectorised env")[0].split("\n1-min load average at the end")[0].rstrip("\n") + "\n\n"
    payload["env_machine"] = machine()
    lines = env_section(payload, args)
    lines.insert(1, f"(re-measured separately: load {payload['env_machine']['load_avg_1min']}, {payload['env_machine']['date']})")
    write("throughput", payload, md + "\n".join(lines) + "\n")
    return payload


if __name__ == "__main__":
    main()

"""Benchmark: the cost of S(t) and of gradients relative to a plain solve; sweep throughput.

    /work/venv/bin/python bench/sensitivity.py [--quick] [--with-m0] [--sizes 1,8,64,512,4096]

Writes bench/results/sensitivity.json and bench/results/sensitivity.md. All in one process, so
the numbers are comparable with each other (not with runs on another load: the machine is
shared; the load average is recorded).

1. Sensitivity cost on M2 m2-disengage-max (0.2 s, Rodas5P, rtol = atol = 1e-6), six
   parameters of Fig. 4.2: plain solve, forward S, reverse S (jacrev), reverse gradient of a
   scalar loss, the sensitivity equation; the median of repeated calls after a warm-up, and the
   compilation time (first call minus median). Optionally the same for M0 (2 parameters).
2. Sweep throughput: trajectories per second of `epcjax.analysis.sweep` (vmap over the parameter vector,
   one chunk of the batch size) for batch sizes 1..4096 of randomly perturbed (A_pst, V_d, k_pst,
   p_amb), against a Python loop over scipy ``solve_ivp`` (Radau and LSODA) on the same M2
   (a NumPy port of the same equations, checked against the JAX vector field), at matched
   accuracy: each peer's tolerance is the loosest whose error against a DOP853 rtol 1e-13
   reference is no larger than epcjax's.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import epcjax  # noqa: E402
from epcjax.analysis import sensitivity as sens  # noqa: E402
from epcjax.analysis.sweep import sweep  # noqa: E402

RESULTS = ROOT / "bench" / "results"


def _timed(fn, repeat: int):
    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    return out, {"median_s": med, "min_s": min(times), "first_call_s": first, "compile_s": max(first - med, 0.0)}


def bench_sensitivity(model_name: str, scenario: str, names, repeat: int, t0=None, t1=None) -> dict:
    model = epcjax.make_model(model_name)
    pr = sens.make_problem(model, scenario, names, t0=t0, t1=t1, n_save=201)
    cfg = epcjax.SolverConfig()
    fwd = sens.with_adjoint(cfg, "forward")
    lam = pr.nominal
    scale = jnp.asarray(model.state_scale)
    plain = eqx.filter_jit(sens.trajectory)

    def objective(traj):
        return jnp.mean((traj.y / scale) ** 2)

    rows = {}
    traj, rows["plain solve"] = _timed(lambda: plain(pr, lam, cfg).y, repeat)
    _, rows["forward S (jacfwd)"] = _timed(lambda: sens.forward_jacobian(pr, lam, fwd)[0], repeat)
    _, rows["reverse S (jacrev)"] = _timed(lambda: sens.reverse_jacobian(pr, lam, cfg)[0], max(1, repeat // 2))
    _, rows["reverse gradient (grad of a scalar)"] = _timed(lambda: sens._value_and_grad(pr, objective, lam, cfg)[1], repeat)
    _, rows["sensitivity equation (4.38)"] = _timed(lambda: sens._equation(pr, lam, cfg).y, repeat)
    base = rows["plain solve"]["median_s"]
    for r in rows.values():
        r["relative_to_plain"] = r["median_s"] / base
    steps = int(plain(pr, lam, cfg).num_steps)
    return {"model": model_name, "scenario": scenario, "params": list(names), "t0": float(pr.t0), "t1": float(pr.t1),
            "solver": cfg.solver_name, "rtol": float(cfg.rtol), "plain_steps": steps, "rows": rows}  # fmt: skip


# --- the peer: M2 under sigma_max(p), a NumPy/scalar port of the same equations ----------------


def m2_numpy(params):
    p = params
    d, c, pst = p.disturbances, p.constants, p.piston
    V_d, A, m, k = float(p.chamber.V_d), float(pst.A_pst), float(pst.m_pst), float(pst.k_pst)
    R, T, p_amb, p_sup, kappa = float(c.R), float(d.T_amb), float(d.p_amb), float(d.p_sup), float(c.kappa)
    c1, c2, c3, sc = (float(v) for v in (p.load.c1, p.load.c2, p.load.c3, p.load.scale))
    A_eff = float(p.small.A_eff + p.big.A_eff)
    w = 1e-3  # Smoothing.Pi
    Pi_c = (2.0 / (kappa + 1.0)) ** (kappa / (kappa - 1.0))
    rho = p_sup / (R * T)
    e1, e2, kk = 2.0 / kappa, (kappa + 1.0) / kappa, 2.0 * kappa / (kappa - 1.0)

    def ramp(x):
        if x >= 0.5 * w:
            return x
        t = min(max((x + 0.5 * w) / w, 0.0), 1.0)
        return w * (t**3 - 0.5 * t**4)

    def rhs(_t, y):
        pch, v, x = y
        V = V_d + A * x
        Pi = pch / p_sup
        Pc = Pi_c + ramp(Pi - Pi_c) - ramp(Pi - 1.0)
        q = kk * (Pc**e1 - Pc**e2)
        sigma = A_eff * math.sqrt(p_sup * rho) * (math.sqrt(q) if q > 0 else 0.0)
        fl2 = sc * (c1 * x + c2 * x * x + c3 * x * x * x)
        return [-pch * v * A / V + R * T / V * sigma, ((pch - p_amb) * A - fl2 - k * v) / m, v]

    return rhs


def bench_throughput(sizes, quick: bool) -> dict:
    from scipy.integrate import solve_ivp

    from epcjax.inputs import MaxMassFlow

    m2 = epcjax.make_model("m2")
    scen = "m2-disengage-max"
    t1, n_save = 0.2, 201
    ts = np.linspace(0.0, t1, n_save)
    y0 = np.asarray([1e5, 0.0, 0.0])
    scale = np.asarray(m2.state_scale)
    names = ("A_pst", "V_d", "k_pst", "p_amb")
    nominal = {n: float(epcjax.params.get(m2.params, n)) for n in names}
    rng = np.random.default_rng(0)
    n_max = max(sizes)
    spread = {"A_pst": 0.1, "V_d": 0.1, "k_pst": 0.1, "p_amb": 0.05}  # p_amb stays inside IC2
    members = [{n: nominal[n] * (1 + spread[n] * (2 * rng.random() - 1)) for n in names} for _ in range(n_max)]

    # The port equals the JAX vector field (closed loop with sigma_max).
    rhs = m2_numpy(m2.params)
    for y in ([1e5, 0.0, 0.0], [3.1e5, 0.12, 6e-3], [9.4e5, -0.05, 14e-3], [5.2e5, 0.3, 1e-3]):
        ref = np.asarray(m2.vector_field(0.0, jnp.asarray(y), MaxMassFlow(1)(0.0, jnp.asarray(y), m2)))
        assert np.allclose(rhs(0.0, y), ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max()), (rhs(0.0, y), ref)

    def scipy_run(params, method, rtol):
        f = m2_numpy(params)
        return solve_ivp(f, (0.0, t1), y0, method=method, t_eval=ts, rtol=rtol, atol=rtol * scale)

    check = members[:8]
    refs = [scipy_run(epcjax.params.replace(m2.params, **mb), "DOP853", 1e-13).y.T for mb in check]

    def err(ys):
        return max(float(np.max(np.abs(y - r) / scale)) for y, r in zip(ys, refs))

    cfg = epcjax.SolverConfig()
    acc = sweep(m2, scen, members=check, n_save=n_save, config=cfg, chunk_size=len(check), progress=False)
    e_epc = err(list(acc.y))
    rows = []
    for B in sizes:
        mb = members[:B]
        t = time.perf_counter()
        sweep(m2, scen, members=mb, n_save=n_save, config=cfg, chunk_size=B, progress=False)
        first = time.perf_counter() - t
        t = time.perf_counter()
        r = sweep(m2, scen, members=mb, n_save=n_save, config=cfg, chunk_size=B, progress=False)
        run = time.perf_counter() - t
        rows.append({"batch": B, "first_call_s": first, "run_s": run, "traj_per_s": B / run,
                     "failed": int((~r.ok).sum()), "max_steps": int(r.num_steps.max())})  # fmt: skip
        print(f"  epcjax batch {B:5d}: {B / run:9.1f} traj/s (first call {first:.1f} s)", flush=True)
    peers = {}
    n_loop = 4 if quick else 16
    for method in ("Radau", "LSODA"):
        chosen = None
        for rtol in (1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 1e-7, 1e-8, 1e-9):  # loosest first
            ys = [scipy_run(epcjax.params.replace(m2.params, **mb), method, rtol).y.T for mb in check]
            e = err(ys)
            chosen = {"rtol": rtol, "error": e}
            if e <= e_epc:
                break
        plist = [epcjax.params.replace(m2.params, **mb) for mb in members[:n_loop]]
        t = time.perf_counter()
        for prm in plist:
            sol = scipy_run(prm, method, chosen["rtol"])
        run = time.perf_counter() - t
        peers[method] = {**chosen, "n_trajectories": n_loop, "run_s": run, "traj_per_s": n_loop / run,
                         "nfev_last": int(sol.nfev)}  # fmt: skip
        print(f"  scipy {method}: rtol {chosen['rtol']:g} (error {chosen['error']:.2e}), {n_loop / run:.1f} traj/s", flush=True)
    return {"model": "m2", "scenario": scen, "t1": t1, "n_save": n_save, "swept": list(names), "perturbation": "uniform, +-10 % (p_amb +-5 %)",
            "epcjax": {"solver": cfg.solver_name, "rtol": float(cfg.rtol), "error_vs_reference": e_epc, "rows": rows},
            "scipy": peers, "devices": [str(d) for d in jax.devices()]}  # fmt: skip


def _markdown(res: dict) -> str:
    lines = ["# Sensitivity and sweep benchmark", "",
             f"Machine: {res['machine']['cpus']} CPU cores shared with other work (load average "
             f"{res['machine']['load_before']} before, {res['machine']['load_after']} after), JAX {res['machine']['jax']}, "
             f"devices {res['throughput']['devices'] if 'throughput' in res else '-'}.", ""]  # fmt: skip
    for block in res["sensitivity"]:
        lines += [f"## {block['model'].upper()} {block['scenario']} ({block['t0']}..{block['t1']} s), "
                  f"{len(block['params'])} parameters, {block['solver']} rtol {block['rtol']:g}, {block['plain_steps']} steps",
                  "", "| what | median [s] | x plain solve | compile [s] |", "|---|---|---|---|"]  # fmt: skip
        for k, r in block["rows"].items():
            lines.append(f"| {k} | {r['median_s']:.4f} | {r['relative_to_plain']:.2f} | {r['compile_s']:.1f} |")
        lines.append("")
    if "throughput" in res:
        th = res["throughput"]
        ep = th["epcjax"]
        lines += [f"## Sweep throughput, M2 {th['scenario']} ({th['t1']} s, {th['n_save']} outputs), "
                  f"{', '.join(th['swept'])} perturbed {th['perturbation']}", "",
                  f"epcjax: {ep['solver']} rtol {ep['rtol']:g}, max error vs DOP853 1e-13 reference "
                  f"{ep['error_vs_reference']:.2e} (in units of the state scales).", "",
                  "| batch | trajectories/s | first call [s] (compile + run) | max steps |", "|---|---|---|---|"]  # fmt: skip
        for r in ep["rows"]:
            lines.append(f"| {r['batch']} | {r['traj_per_s']:.1f} | {r['first_call_s']:.1f} | {r['max_steps']} |")
        lines += ["", "| peer (Python loop) | rtol for matched accuracy | error | trajectories/s |", "|---|---|---|---|"]
        for k, r in th["scipy"].items():
            lines.append(f"| scipy solve_ivp {k} | {r['rtol']:g} | {r['error']:.2e} | {r['traj_per_s']:.1f} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats and batch sizes")
    ap.add_argument("--with-m0", action="store_true", help="also M0, 2 parameters (minutes of compilation)")
    ap.add_argument("--sizes", default=None, help="comma-separated batch sizes (default 1,8,64,512,4096)")
    ap.add_argument("--no-throughput", action="store_true")
    args = ap.parse_args()
    repeat = 3 if args.quick else 7
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else ([1, 16, 256] if args.quick else [1, 8, 64, 512, 4096])
    res = {"machine": {"cpus": os.cpu_count(), "load_before": round(os.getloadavg()[0], 2), "jax": jax.__version__}}
    print("sensitivity cost, M2 (6 parameters)", flush=True)
    res["sensitivity"] = [bench_sensitivity("m2", "m2-disengage-max", sens.FIG42_PARAMS, repeat)]
    if args.with_m0:
        print("sensitivity cost, M0 (2 parameters)", flush=True)
        res["sensitivity"].append(bench_sensitivity("m0", "disengage-both", ("alpha", "A_pst"), 3, t0=0.04, t1=0.12))
    if not args.no_throughput:
        print("sweep throughput", flush=True)
        res["throughput"] = bench_throughput(sizes, args.quick)
    res["machine"]["load_after"] = round(os.getloadavg()[0], 2)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "sensitivity.json").write_text(json.dumps(res, indent=2) + "\n")
    md = _markdown(res)
    (RESULTS / "sensitivity.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

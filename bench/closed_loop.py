"""Benchmarks of the control issue (writes bench/results/control/bench.json and bench.md).

1. Wall time of one closed-loop 18 s engagement test on M0 (SMC3: SMC + dynamic mass-flow
   decomposition, 5 ms): the compiled loop's run time (median over ``--repeats`` runs after the
   first, which includes compilation; the compile-inclusive first run is reported separately).
2. Robustness sweep the thesis could not afford: a vmapped batch of closed loops over perturbed
   plants - V_d +/-50 %, the clutch characteristic scale +/-30 %, the disturbance box IC2 -
   with the controllers' nominal design, both test sequences; throughput, the spread of chi and
   the pass rate of the spec (per entry and all entries without the two |eps|_2).
   On M2 (SMC, LQ, Hinf) by default; on M0 (SMC3) with ``--m0-batch N`` (slow on a CPU: the
   batch runs in lockstep, about N times one run).

    python bench/closed_loop.py [--repeats 3] [--batch 64] [--m0-batch 0] [--skip-m0-wall]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

warnings.filterwarnings("ignore", category=FutureWarning)

OUT = Path(__file__).resolve().parent / "results" / "control"


def perturbations(n: int, seed: int = 0, model: str = "m2") -> dict:
    """n random plants: V_d x U(0.5, 1.5), Fl scale x U(0.7, 1.3), disturbances uniform in IC2."""
    from epcjax.params import IC2_BOX

    rng = np.random.default_rng(seed)
    th = {"V_d_factor": rng.uniform(0.5, 1.5, n), "Fl_scale": rng.uniform(0.7, 1.3, n)}
    for k, (lo, hi) in IC2_BOX.items():
        th[k] = rng.uniform(lo, hi, n)
    return th


def perturbed_params(model: str, th):
    import epcjax
    from epcjax.params import default_params, replace

    p = default_params(model)
    return replace(p, V_d=p.chamber.V_d * th["V_d_factor"], Fl_scale=th["Fl_scale"], U_sup=th["U_sup"],
                   p_sup=th["p_sup"], T_sup=th["T_sup"], p_amb=th["p_amb"], T_amb=th["T_amb"])  # fmt: skip


def sweep(controller: str, n: int, seed: int = 0, progress: bool = True) -> dict:
    import jax.numpy as jnp

    from epcjax.control import benchmark as B
    from epcjax.control import indices as I
    from epcjax.control.loop import batch_simulate
    from epcjax.control.sequences import engagement_test, step_test

    model = B.PLANT[controller]
    th_np = perturbations(n, seed, model)
    th = {k: jnp.asarray(v) for k, v in th_np.items()}
    base = B.make_loop(controller)  # designs the controller once (H-inf synthesis etc.)
    import equinox as eqx

    def make(t):
        return eqx.tree_at(lambda lp: lp.plant, base, type(base.plant)(params=perturbed_params(model, t),
                                                                        smoothing=base.plant.smoothing))  # fmt: skip

    t0 = time.perf_counter()
    rs = batch_simulate(make, th, step_test(), progress=progress, desc=f"{controller} sweep step")
    t1 = time.perf_counter()
    re = batch_simulate(make, th, engagement_test(), progress=progress, desc=f"{controller} sweep engagement")
    t2 = time.perf_counter()
    inds = [I.all_indices(a.columns, b.columns) for a, b in zip(rs, re)]
    chis = np.array([d["chi"] for d in inds])
    passes = [I.spec_pass(d) for d in inds]
    per_entry = {k: float(np.mean([p[k] for p in passes])) for k in I.INDEX_NAMES}
    all_wo = [all(v for k, v in p.items() if not k.startswith("eps2")) for p in passes]
    failed = int(sum(a.n_failed + b.n_failed for a, b in zip(rs, re)))
    sim_s = n * (9.0 + 18.0)
    return {
        "controller": controller, "plant": model, "batch": n, "seed": seed,
        "wall_s": {"step": t1 - t0, "engagement": t2 - t1, "total": t2 - t0},
        "throughput_loops_per_s": 2 * n / (t2 - t0), "simulated_s_per_wall_s": sim_s / (t2 - t0),
        "chi": {"min": float(np.nanmin(chis)), "p10": float(np.nanpercentile(chis, 10)),
                "median": float(np.nanmedian(chis)), "p90": float(np.nanpercentile(chis, 90)),
                "max": float(np.nanmax(chis)), "nan": int(np.sum(~np.isfinite(chis)))},
        "pass_rate_all_without_eps2": float(np.mean(all_wo)), "pass_rate_per_entry": per_entry,
        "failed_intervals": failed,
        "worst_member": {k: float(v[int(np.nanargmin(chis))]) for k, v in th_np.items()} if np.any(np.isfinite(chis)) else None,
    }  # fmt: skip


def m0_engagement_wall(repeats: int, progress: bool = True) -> dict:
    from epcjax.control import benchmark as B
    from epcjax.control.loop import simulate
    from epcjax.control.sequences import engagement_test

    loop = B.make_loop("SMC3")
    ref = engagement_test()
    runs = []
    for k in range(repeats):
        r = simulate(loop, ref, progress=progress, desc=f"SMC3 engagement {k + 1}/{repeats}")
        runs.append({"wall_s": r.wall_s, "first_chunk_s": r.first_chunk_s, "run_s_est": r.run_s,
                     "solver_steps": r.total_steps, "failed_intervals": r.n_failed})  # fmt: skip
    later = [x["wall_s"] for x in runs[1:]] or [runs[0]["run_s_est"]]
    return {"controller": "SMC3", "test": "engagement (18 s, 3600 intervals of 5 ms)", "repeats": repeats, "runs": runs,
            "median_wall_s_compiled": statistics.median(later), "first_wall_s_incl_compile": runs[0]["wall_s"]}  # fmt: skip


def lut_accuracy() -> dict:
    """The dynamic decomposition's mean flow on M0 (steady PWM, p_ch held by the 1 m^3
    measurement chamber, 24 V) versus the demand: 24 cases - the small valve alone at 5, 20, 50,
    80 % of its fully open flow and small + 30 / 70 % of the big one, load and exhaust, at
    p_ch = 1.5 and 3 bar."""
    import equinox as eqx
    import jax.numpy as jnp

    from epcjax.control.massflow import load_lut, mean_flow_on_m0, valve_max_flows
    from epcjax.params import default_params

    lut = load_lut()
    p = default_params("m0")
    f = eqx.filter_jit(lambda sig, pc: mean_flow_on_m0(sig, pc, 24.0, lut=lut)[::2])
    rows = []
    t0 = time.perf_counter()
    for p_ch in (1.5e5, 3e5):
        sm = np.asarray(valve_max_flows(p, p_ch, 9.5e5))
        for direction, (a, b, sign) in (("load", (sm[0], sm[1], 1.0)), ("exhaust", (sm[2], sm[3], -1.0))):
            demands = [(f"small {int(100 * fr)} %", fr * a) for fr in (0.05, 0.2, 0.5, 0.8)]
            demands += [(f"small + big {int(100 * fr)} %", a + fr * b) for fr in (0.3, 0.7)]
            for label, d in demands:
                m, code = f(jnp.asarray(sign * d), jnp.asarray(p_ch))
                rows.append({"p_ch_Pa": p_ch, "direction": direction, "case": label, "demand_kg_s": sign * d,
                             "mean_kg_s": float(m), "rel_error": float(m) / (sign * d) - 1.0, "result_code": int(code)})  # fmt: skip
    errs = np.abs([r["rel_error"] for r in rows])
    return {"cases": rows, "max_abs_rel_error": float(errs.max()), "median_abs_rel_error": float(np.median(errs)),
            "wall_s": time.perf_counter() - t0}  # fmt: skip


def hinf_radius() -> dict:
    """Spectral radius of the sampled H-inf loop (M2 linearised at rest states, 5 ms ZOH) for the
    thesis' continuous design (Tustin) and the sampled-data design, over beta (the weight of
    L_f^3 h in the linearising law): how HINF_BETA was chosen (docs/control.md)."""
    import equinox as eqx

    from epcjax.control.hinf import HInfController, sampled_radius

    xs = np.array([0.25, 0.5, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]) * 1e-3
    out = {"strokes_m": xs.tolist(), "designs": []}
    cont = HInfController.design(sampled=False, beta=1.0)
    samp = HInfController.design()
    for label, base, betas in (("continuous (thesis), Tustin", cont, (1.0,)),
                               ("sampled-data (w-plane)", samp, (0.3, 0.5, 0.7, 0.75, 0.8, 0.85, 0.9, 1.0))):  # fmt: skip
        for b in betas:
            r = sampled_radius(eqx.tree_at(lambda c: c.beta, base, b), xs)
            out["designs"].append({"design": label, "gamma": base.gamma, "beta": b, "radius": r.tolist(),
                                   "max_radius": float(r.max())})  # fmt: skip
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="M0 engagement runs (the first includes compilation)")
    ap.add_argument("--batch", type=int, default=64, help="M2 robustness batch size")
    ap.add_argument("--controllers", default="SMC,LQ,Hinf", help="M2 controllers of the sweep")
    ap.add_argument("--m0-batch", type=int, default=0, help="M0 (SMC3) robustness batch size (0: skip)")
    ap.add_argument("--skip-m0-wall", action="store_true", help="skip the M0 engagement wall time")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--lut-check", action="store_true",
                    help="only the dynamic decomposition's mean-flow accuracy on M0 (lut_check.json/.md)")  # fmt: skip
    ap.add_argument("--hinf-radius", action="store_true",
                    help="only the H-inf sampled-loop spectral radii over stroke and beta (hinf_radius.json/.md)")  # fmt: skip
    args = ap.parse_args(argv)
    if args.hinf_radius:
        from epcjax.io import write_json

        res = hinf_radius()
        OUT.mkdir(parents=True, exist_ok=True)
        write_json(OUT / "hinf_radius.json", res)
        xs = res["strokes_m"]
        lines = ["# H-inf: spectral radius of the sampled loop (bench/closed_loop.py --hinf-radius)", "",
                 "M2 linearised at rest states, 5 ms ZOH; < 1 is stable.", "",
                 "| design | gamma | beta | max | " + " | ".join(f"{1e3 * x:g} mm" for x in xs) + " |",
                 "|---|---|---|---|" + "---|" * len(xs)]  # fmt: skip
        for d in res["designs"]:
            lines.append(f"| {d['design']} | {d['gamma']:.1f} | {d['beta']:g} | {d['max_radius']:.4f} | "
                         + " | ".join(f"{v:.4f}" for v in d["radius"]) + " |")  # fmt: skip
        (OUT / "hinf_radius.md").write_text("\n".join(lines) + "\n")
        print("\n".join(lines))
        return 0
    if args.lut_check:
        from epcjax.io import write_json

        res = lut_accuracy()
        OUT.mkdir(parents=True, exist_ok=True)
        write_json(OUT / "lut_check.json", res)
        lines = ["# Dynamic decomposition: mean flow on M0 vs demand (bench/closed_loop.py --lut-check)", "",
                 f"max |rel. error| {100 * res['max_abs_rel_error']:.1f} %, median "
                 f"{100 * res['median_abs_rel_error']:.1f} % over {len(res['cases'])} cases", "",
                 "| p_ch [bar] | direction | case | demand [g/s] | mean on M0 [g/s] | rel. error |", "|---|---|---|---|---|---|"]  # fmt: skip
        for r in res["cases"]:
            lines.append(f"| {r['p_ch_Pa'] / 1e5:g} | {r['direction']} | {r['case']} | {1e3 * r['demand_kg_s']:.3f} | "
                         f"{1e3 * r['mean_kg_s']:.3f} | {100 * r['rel_error']:+.1f} % |")  # fmt: skip
        (OUT / "lut_check.md").write_text("\n".join(lines) + "\n")
        print(lines[2])
        return 0
    import jax

    import epcjax

    res = {"machine": {"python": sys.version.split()[0], "platform": platform.platform(), "jax": jax.__version__,
                       "devices": [str(d) for d in jax.devices()], "epcjax": epcjax.__version__}}  # fmt: skip
    if not args.skip_m0_wall:
        res["m0_engagement"] = m0_engagement_wall(args.repeats, not args.no_progress)
        print(json.dumps(res["m0_engagement"], indent=1), flush=True)
    res["sweeps"] = []
    for c in [c.strip() for c in args.controllers.split(",") if c.strip()]:
        s = sweep(c, args.batch, progress=not args.no_progress)
        res["sweeps"].append(s)
        print(json.dumps({k: s[k] for k in ("controller", "batch", "wall_s", "chi", "pass_rate_all_without_eps2")}), flush=True)
    if args.m0_batch > 0:
        s = sweep("SMC3", args.m0_batch, progress=not args.no_progress)
        res["sweeps"].append(s)
    OUT.mkdir(parents=True, exist_ok=True)
    from epcjax.io import write_json

    write_json(OUT / "bench.json", res)
    (OUT / "bench.md").write_text(_markdown(res))
    print(f"wrote {OUT / 'bench.json'} and {OUT / 'bench.md'}")
    return 0


def _markdown(res: dict) -> str:
    lines = ["# Control benchmarks (bench/closed_loop.py)", "", f"Machine: {res['machine']}", ""]
    if "m0_engagement" in res:
        m = res["m0_engagement"]
        lines += ["## One closed-loop 18 s engagement test on M0 (SMC3)", "",
                  f"- median wall time, compiled: {m['median_wall_s_compiled']:.1f} s (repeats: {m['repeats']})",
                  f"- first run incl. compilation: {m['first_wall_s_incl_compile']:.1f} s",
                  f"- solver steps per run: {m['runs'][0]['solver_steps']}", ""]  # fmt: skip
    lines += ["## Robustness sweeps (V_d +/-50 %, Fl scale +/-30 %, IC2 box; nominal controller design)", "",
              "| controller | plant | batch | wall [s] | loops/s | sim s per wall s | chi min / p10 / median / p90 / max | pass rate (all spec entries but eps2) |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for s in res["sweeps"]:
        c = s["chi"]
        lines.append(f"| {s['controller']} | {s['plant']} | {s['batch']} | {s['wall_s']['total']:.1f} | "
                     f"{s['throughput_loops_per_s']:.3f} | {s['simulated_s_per_wall_s']:.2f} | "
                     f"{c['min']:.3f} / {c['p10']:.3f} / {c['median']:.3f} / {c['p90']:.3f} / {c['max']:.3f} | "
                     f"{100 * s['pass_rate_all_without_eps2']:.0f} % |")  # fmt: skip
    lines.append("")
    for s in res["sweeps"]:
        pr = s["pass_rate_per_entry"]
        lines.append(f"{s['controller']} pass rate per entry: " + ", ".join(f"{k} {100 * v:.0f} %" for k, v in pr.items()))
        lines.append("")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())

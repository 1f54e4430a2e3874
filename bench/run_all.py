"""Run every benchmark and write bench/results/SUMMARY.md.

    python bench/run_all.py [--quick | --full] [--skip NAME ...] [--summary-only]

Runs, one after another in fresh processes (so that no two compete for the CPU): bench/solve.py
(if present), work_precision.py, throughput.py, gradients.py, compile_time.py, m0_env_bound.py,
split_scheme.py, rosenbrock_paths.py, regression.py, sweep_cluster.py, env_peers.py, batch_m0.py,
m0_steps.py (untimed); each writes
bench/results/<name>.json and .md. Then SUMMARY.md: the machine, the key numbers (medians,
ratios) and each target of the issue marked met or not met. The default is a reduced form
sized for the shared 2-core machine (M0 work precision on 1e-4..1e-8 with five methods, M0
throughput to batch 256, env-like rollouts of 20 control steps, every compile-time entry point);
``--full`` runs everything at the benchmarks' own defaults. ``--quick`` shrinks the runs (fewer
rounds, M0 throughput to batch 16, env batch 64) for a smoke test; ``--summary-only`` rebuilds
the summary from existing JSON files.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from _common import RESULTS

HERE = Path(__file__).resolve().parent

# The default run is the reduced form that fits this shared 2-core machine (about 25 min);
# ``--full`` runs every benchmark at its own defaults (full tolerance grids, all M0 methods).
M0_WP_METHODS = ["epcjax rodas5p", "diffrax kvaerno5+newton", "casadi cvodes", "casadi idas", "scipy LSODA"]
BENCHES = {
    "solve": ["--repeats", "3"],
    "work_precision": ["--budget", "8", "--rounds", "3", "--m0-tols", "1e-4", "1e-5", "1e-6", "1e-7", "1e-8",
                       "--m0-methods", *M0_WP_METHODS],
    "throughput": ["--batches", "1", "16", "256", "4096", "--m0-max-batch", "256", "--budget", "30",
                   "--env-batch", "1024", "--env-steps", "20"],
    "gradients": ["--rounds", "3"],
    "compile_time": [],
    "env_peers": ["--rounds", "3", "--steps", "60", "--calls", "3"],
    "m0_env_bound": ["--batch", "1024", "--steps", "10", "--iters", "50", "--rounds", "3"],
    "split_scheme": ["--batch", "1024", "--rounds", "3"],
    "rosenbrock_paths": ["--rounds", "5"],
    "regression": ["--rounds", "6"],
    "sweep_cluster": [],
    "batch_m0": ["--rounds", "3"],
    "m0_steps": [],
}
FULL = {name: [] for name in BENCHES}
QUICK = {
    "solve": ["--repeats", "2"],
    "work_precision": ["--budget", "5", "--rounds", "3", "--models", "m2", "m1"],
    "throughput": ["--batches", "1", "16", "--m0-max-batch", "16", "--env-batch", "64", "--env-steps", "20"],
    "gradients": ["--rounds", "2"],
    "compile_time": ["--only", "simulate M2"],
    "env_peers": ["--rounds", "1", "--steps", "5", "--batches", "64", "--calls", "1", "--accuracy-steps", "3",
                  "--accuracy-seeds", "1", "--cvodes-tols", "1e-4", "--loose-tol", "0", "--parts-batch", "64"],
    "m0_env_bound": ["--batch", "64", "--steps", "3", "--iters", "20", "--rounds", "2"],
    "split_scheme": ["--batch", "64", "--rounds", "2", "--rollout-batch", "8", "--rollout-steps", "5"],
    "rosenbrock_paths": ["--rounds", "2", "--t1", "0.1"],
    "regression": ["--rounds", "1", "--repeats", "2", "--min-seconds", "0.2"],
    "sweep_cluster": ["--quick"],
    "batch_m0": ["--batch", "16", "--loop", "4", "--rounds", "1"],
    "m0_steps": ["--sets", "4"],
}


def run(name: str, extra: list[str]) -> dict:
    path = HERE / f"{name}.py"
    if not path.exists():
        return {"name": name, "skipped": "not present"}
    t = time.perf_counter()
    out = subprocess.run([sys.executable, str(path), *extra], cwd=HERE, capture_output=True, text=True)
    wall = time.perf_counter() - t
    (RESULTS / f"{name}.log").write_text(out.stdout + "\n--- stderr ---\n" + out.stderr[-20000:])
    print(f"{name}: exit {out.returncode} in {wall:.0f} s", flush=True)
    return {"name": name, "returncode": out.returncode, "wall_s": wall, "args": extra}


def _load(name):
    p = RESULTS / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _fmt(v, nd=3):
    return "-" if v is None else f"{v:.{nd}g}"


def summary(runs: list[dict]) -> str:
    wp, tp, gr, ct, sv, eb, ss, rp, rg, sc, envp, bm = (_load(n) for n in (
        "work_precision", "throughput", "gradients", "compile_time", "solve", "m0_env_bound", "split_scheme",
        "rosenbrock_paths", "regression", "sweep_cluster", "env_peers", "batch_m0"))
    mach = next((d["machine"] for d in (wp, tp, gr, ct, sv) if d), {})
    L = ["# Benchmark summary", "",
         f"Machine: {mach.get('cpu')}, {mach.get('cores')} cores **shared with other engineers' jobs** (1-min load "
         f"averages at the start of each benchmark: " + ", ".join(
             f"{n} {d['machine'].get('load_avg_1min'):.1f}" for n, d in
             (("work_precision", wp), ("throughput", tp), ("gradients", gr), ("compile_time", ct), ("solve", sv)) if d)
         + f"), jax {mach.get('jax')}, backend {mach.get('backend')}; {mach.get('date')}. Timings are medians of "
         "repeated runs, measured round-robin in one process where they are compared; absolute times drift with "
         "the load, the ratios are the result. Reproduce: `python bench/run_all.py`.", ""]  # fmt: skip
    targets = []  # (target, measured, met)

    # single run at matched accuracy
    if wp:
        L += ["## Single run at matched accuracy (`work_precision.json`, head-to-head)", "",
              "| model | CVODES err @1e-6 | run | median [s] | error | time / fastest epcjax |", "|---|---|---|---|---|---|"]  # fmt: skip
        for model, e in wp["models"].items():
            h = e["head_to_head"]
            for k, r in h.get("timings", {}).items():
                L.append(f"| {model.upper()} | {h['cvodes_error_at_1e-6']:.1e} | {k} | {r['median_s']:.4f} | "
                         f"{r['error']:.1e} | {r['ratio_to_epcjax']:.2f} |")  # fmt: skip
        L.append("")
        h = wp["models"].get("m0", {}).get("head_to_head", {})
        if "timings" in h:
            t = h["timings"]
            ep = t[h["fastest_epcjax"]]["median_s"]
            cv = t["casadi cvodes @1e-6"]["median_s"]
            sp = t["scipy LSODA @1e-6"]["median_s"]
            kv = t["diffrax kvaerno5+newton @1e-6"]["median_s"]
            targets.append(("M0 single run at matched accuracy no slower than CVODES",
                            f"epcjax {ep:.3f} s vs CVODES {cv:.3f} s (epcjax / CVODES = {ep / cv:.2f})", ep <= cv))
            targets.append(("M0 single run >= 10x faster than scipy's best (LSODA)",
                            f"LSODA {sp:.2f} s / epcjax {ep:.3f} s = {sp / ep:.1f}x", sp / ep >= 10))
            targets.append(("(context) speed-up over the plain diffrax set-up (Kvaerno5 + Newton, rtol 1e-6; issue: ~20x needed)",
                            f"{kv / ep:.1f}x", None))  # fmt: skip
    # gradients
    if gr:
        t = gr["timings"]
        s_t = t[gr["best_forward"]]
        g_t = t[gr["best_reverse"]] if gr.get("best_reverse") else None
        c_t = t["casadi cvodes forward sens, final state"]
        L += ["## Gradients, M0 (`gradients.json`)", "",
              "| run | median [s] | x own plain solve | x fastest epcjax plain solve |", "|---|---|---|---|"]  # fmt: skip
        for k, r in t.items():
            xf = r.get("x_fastest_epcjax_plain_solve")
            L.append(f"| {k} | {r['median_s']:.3f} | {r['x_own_plain_solve']:.2f} | {'-' if xf is None else f'{xf:.2f}'} |")
        a = gr["sensitivity_agreement_at_t1"]
        L += ["", "S(t1) agreement with CVODES 1e-10: " + ", ".join(f"{k} {v:.1e}" for k, v in a.items())
              + "; reverse gradient vs central differences: "
              + ", ".join(f"{k} {v:.1e}" for k, v in gr["gradient_vs_central_differences"].items())
              + ("; reverse vs forward mode (same discretisation): "
                 + ", ".join(f"{k} {v:.1e}" for k, v in gr["reverse_vs_forward_mode"].items())
                 if "reverse_vs_forward_mode" in gr else "") + ".", ""]  # fmt: skip
        targets.append(("S(t) of M0, 6 params, faster than CVODES forward sensitivities",
                        f"{gr['best_forward']} {s_t['median_s']:.2f} s vs CVODES final-state sens {c_t['median_s']:.2f} s",
                        s_t["median_s"] < c_t["median_s"]))  # fmt: skip
        targets.append(("S(t) <= 3x a plain solve (same solver and tolerance)",
                        f"{s_t['x_own_plain_solve']:.2f}x ({s_t['x_fastest_epcjax_plain_solve']:.2f}x the fastest plain solve)",
                        s_t["x_own_plain_solve"] <= 3))  # fmt: skip
        targets.append(("reverse-mode gradient <= 4x a plain solve (same solver and tolerance)",
                        f"{g_t['x_own_plain_solve']:.2f}x ({g_t['x_fastest_epcjax_plain_solve']:.2f}x the fastest plain solve)"
                        if g_t else "no finite, accurate gradient", bool(g_t and g_t["x_own_plain_solve"] <= 4)))  # fmt: skip
    # throughput
    if tp:
        L += ["## Batch throughput (`throughput.json`)", "",
              "| model | epcjax | batch | runs/s | x CVODES loop (runs/s) |", "|---|---|---|---|---|"]  # fmt: skip
        for model, e in tp["models"].items():
            for label, x in e["epcjax"].items():
                for r in x["rows"]:
                    L.append(f"| {model.upper()} | {label} @{x['tol']:g} | {r['batch']} | {r['runs_per_s']:.3g} | "
                             f"{r['ratio_to_cvodes_loop']:.2f} ({e['cvodes_loop']['runs_per_s']:.3g}) |")  # fmt: skip
        L.append("")
        for model, b, need in (("m1", 4096, 10.0), ("m2", 4096, 10.0), ("m0", 256, 1.0)):
            e = tp["models"].get(model)
            rows = [(label, r) for label, x in (e or {}).get("epcjax", {}).items() for r in x["rows"] if r["batch"] == b]
            name = (f"vmapped {model.upper()} at batch {b} >= 10x a CVODES loop" if need > 1
                    else f"vmapped {model.upper()} at batch {b} faster than a CVODES loop")  # fmt: skip
            if rows:
                label, r = max(rows, key=lambda lr: lr[1]["ratio_to_cvodes_loop"])
                targets.append((name, f"{label}: {r['ratio_to_cvodes_loop']:.2f}x", r["ratio_to_cvodes_loop"] >= need
                                if need > 1 else r["ratio_to_cvodes_loop"] > 1))  # fmt: skip
            else:
                targets.append((name, "not measured in this run", None))
        for model, e in tp.get("env_like", {}).items():
            L += [f"Env-like {model.upper()} ({e['batch']} lanes, 5 ms control steps):", ""]
            for r in e["rows"]:
                what = f"fixed {r['substeps']} steps" if r["scheme"] == "fixed" else f"adaptive rtol {r['rtol']:g}"
                L.append(f"- {what}: {r['plant_steps_per_s']:.3g} plant steps/s, max scaled error "
                         f"{r['max_scaled_error']:.1e}, failed lane-steps {r['failures']}")  # fmt: skip
            L.append("")
        envs = [e for e in tp.get("env", []) if "error" not in e]
        if envs:
            L += ["Vectorised env (envs/core.py, vmapped `ClutchCore.step`):", ""]
            for e in envs:
                L.append(f"- Clutch{e['model'].upper()}-v0 {e['core'] or '(default)'}: batch {e['batch']}, "
                         f"{e['env_steps_per_s']:.3g} env steps/s, truncated {e['truncated']}")  # fmt: skip
            L.append("")
        for model, need in (("m2", 1e5), ("m0", 1e4)):
            name = f"vectorised env epcjax/Clutch{model.upper()}-v0 >= {need:.0e} env steps/s at batch 1024"
            got = [e for e in envs if e["model"] == model and e["batch"] == 1024]
            if got:
                best = max(got, key=lambda e: e["env_steps_per_s"])
                default = next((e for e in got if e["core"] in ({}, None, {"action": "sigma"})), None)
                # met or not on the registered default configuration (what gymnasium.make gives)
                judged = default if default is not None else best
                txt = f"{judged['env_steps_per_s']:.3g} env steps/s ({judged['core'] or 'default'}, the registered default)"
                if judged is not best:
                    txt += f"; best configuration {best['env_steps_per_s']:.3g} ({best['core']})"
                if model == "m0" and eb:
                    txt += (f"; the monolithic solve's estimated ceiling from its vector-field evaluations alone {eb['ceiling_vector_field']:.3g} at batch "
                            f"{eb['batch']} (m0_env_bound.md: {eb['env']['solver_steps_mean']:.0f} solver steps per env step, "
                            f"the target leaves {1e6 * eb['target_budget_per_step_s']:.2f} us per step and lane, one "
                            f"evaluation costs {1e6 * eb['parts']['vector_field']:.2f} us)")
                targets.append((name, txt, judged["env_steps_per_s"] >= need))  # fmt: skip
            else:
                e = tp.get("env_like", {}).get(model)
                ok = [r for r in (e or {}).get("rows", []) if r["failures"] == 0 and r["max_scaled_error"] < 1e-3]
                best = max(ok, key=lambda r: r["plant_steps_per_s"]) if ok else None
                targets.append((name, "env not measured at batch 1024 in this run; plant-step ceiling: "
                                + (f"{best['plant_steps_per_s']:.3g} plant steps/s at batch {e['batch']}" if best else "none"),
                                None))  # fmt: skip
    if eb:
        e, pt = eb["env"], eb["parts"]
        L += ["## The M0 env's ceiling (`m0_env_bound.json`)", "",
              f"Batch {eb['batch']}, {eb['solver']} at {eb['rtol']:g}: {e['solver_steps_mean']:.1f} solver steps per env step "
              f"on average, {e['solver_steps_slowest_lane']:.1f} for the slowest lane; per lane: one vector-field evaluation "
              f"{1e6 * pt['vector_field']:.2f} us, the {eb['evals_per_step']} evaluations of a step "
              f"{1e6 * eb['per_step_vector_field_s']:.1f} us, a measured loop iteration "
              f"{1e6 * eb['measured_per_lane_iteration_s']:.1f} us; the reset {100 * eb['reset_share']:.1f} % of a step. "
              f"Env {eb['measured_env_steps_per_s']:.0f} env steps/s; estimated ceiling from the evaluations alone "
              f"{eb['ceiling_vector_field']:.0f}; the target {eb['target']:.0e} leaves "
              f"{1e6 * eb['target_budget_per_step_s']:.2f} us per solver step and lane."
              + (f" One valve's pulse alone takes {eb['valve_blocks']['small']['steps_mean']:.1f} (small) / "
                 f"{eb['valve_blocks']['big']['steps_mean']:.1f} (big) steps per 5 ms; estimate for a scheme that split off "
                 f"the valve blocks, from the two pulsing valves' own steps alone: {eb['estimate_split_valves']:.2g} env steps/s."
                 if "valve_blocks" in eb else ""), ""]  # fmt: skip
    if ss and ss.get("rows"):
        base = ss["rows"][0]
        L += ["## The split scheme (`split_scheme.json`, `epcjax.solvers._waveform`, the M0 env's default)", "",
              f"One 5 ms interval of random duties, batch {ss['batch']}, bare plant, errors against the monolithic "
              "solve at 1e-9:", ""]  # fmt: skip
        for r in ss["rows"]:
            L.append(f"- {r['scheme']}: {r['plant_steps_per_s']:.0f} plant steps/s "
                     f"({r['plant_steps_per_s'] / base['plant_steps_per_s']:.2f}x), max / RMS scaled error "
                     f"{r['max_scaled_error']:.1e} / {r['rms_scaled_error']:.1e}, failures {r['failures']}")
        if ss.get("rollouts"):
            L += ["", f"Env rollouts ({ss['rollout_steps']} steps, batch {ss['rollout_batch']}) against the adaptive env at 1e-9:", ""]
            for r in ss["rollouts"]:
                L.append(f"- {r['run']}: x_pst max {r['max_x_um']:.2f} um, p_ch max {r['max_p_pa']:.0f} Pa, "
                         f"reward max {r['max_reward']:.1e}, failures {r['failures']}")
        L.append("")
    if rp:
        L += ["## Rodas5P in diffeqsolve against the fused loop (`rosenbrock_paths.json`)", "",
              "| model | same steps | max scaled difference | fused [us/step] | diffeqsolve [us/step] | diffeqsolve / fused |",
              "|---|---|---|---|---|---|"]  # fmt: skip
        for r in rp["rows"]:
            L.append(f"| {r['model'].upper()} | {r['steps']} | {r['max_scaled_difference']:.1e} | {r['fused_us_per_step']:.1f} | "
                     f"{r['diffeqsolve_us_per_step']:.1f} | {r['ratio']:.2f} |")
        L.append("")
    if rg:
        cpu_rows = rg.get("cpu_rows", rg["rows"])
        ins = rg.get("instruction_rows") or [None] * len(cpu_rows)
        L += [f"## This version against {rg['base']}, side by side (`regression.json`)", "",
              "| row | base CPU [s] | new CPU [s] | new / base (instructions) | new / base (CPU) |",
              "|---|---|---|---|---|"]  # fmt: skip
        for r, i in zip(cpu_rows, ins):
            L.append(f"| {r['row']} | {r['base_s']:.4f} | {r['new_s']:.4f} | "
                     f"{'n/a' if i is None else format(i['ratio'], '.3f')} | {r['ratio']:.3f} |")
        L.append("")
        worst = max(rg["rows"], key=lambda r: r["ratio"])
        what = "instructions" if rg.get("instruction_rows") else "CPU time"
        targets.append((f"no row slower than {rg['base']} by more than 5 % (side by side, {what})",
                        f"worst: {worst['row']} {worst['ratio']:.3f}x", worst["ratio"] <= 1.05))
    if sc:
        L += [f"## Sweeps on a local Dask cluster of {sc['workers']} workers (`sweep_cluster.json`)", "",
              "| model | members (horizon) | in process warm [s] | cluster warm [s] | in process / cluster | "
              "worker first chunk, no cache / cache [s] | bit for bit |", "|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in sc["rows"]:
            L.append(f"| {r['model'].upper()} | {r['members']} (0-{r['horizon_s']:g} s) | {r['in_process_warm_s']:.2f} | "
                     f"{r['cluster_warm_s']:.2f} | "
                     f"{r['ratio_warm']:.2f} | {r['first_chunk_no_cache_s']:.1f} / {r['first_chunk_cache_s']:.1f} | "
                     f"{r['equal_bit_for_bit']} |")  # fmt: skip
        L += ["", f"Scheduler overhead {1e3 * sc['scheduler_s_per_task']:.1f} ms per task.", ""]
    # compile
    if ct:
        L += ["## Compile time (`compile_time.json`)", "", (RESULTS / "compile_time.md").read_text().strip(), ""]
        m0 = next((r for r in ct["entries"] if r["what"] == "simulate" and r["model"] == "m0" and "first_process" in r), None)
        if m0:
            targets.append(("first-call compile of the M0 solve <= 10 s", f"{m0['first_process']['compile_s']:.1f} s",
                            m0["first_process"]["compile_s"] <= 10))  # fmt: skip
    if envp:
        L += ["## The M0 env against a CVODES env loop (`env_peers.json`)", "", (RESULTS / "env_peers.md").read_text().strip(), ""]
    if bm:
        L += ["## Batch M0 against a CVODES loop (`batch_m0.json`)", "", (RESULTS / "batch_m0.md").read_text().strip(), ""]
    L += _env_and_compile_targets(envp, ct, tp, bm)
    L += _policy_targets(RESULTS / "rl" / "benchmark-recipe" / "policies.json")
    if sv:
        L += ["## bench/solve.py (default configuration)", "", (RESULTS / "solve.md").read_text().strip(), ""]
    L += ["## Targets", "", "| target | measured | status |", "|---|---|---|"]
    for name, measured, met in targets:
        status = "context" if met is None and name.startswith("(context)") else (
            "not measured" if met is None else ("**met**" if met else "**NOT met**"))
        L.append(f"| {name} | {measured} | {status} |")
    notes = []
    if wp and wp.get("m0_tols"):
        notes.append("M0 work precision on a reduced grid for time: rtol " + ", ".join(f"{t:g}" for t in wp["m0_tols"])
                     + " and the methods listed in work_precision.md (M2, M1: the full 1e-3..1e-9 grid).")
    if tp:
        notes.append("M0 throughput measured up to batch 256 (the target's size); M1/M2 up to 4096.")
        if tp.get("env_machine"):
            notes.append(f"Vectorised env re-measured separately (`throughput.py --env-only`, load "
                         f"{tp['env_machine']['load_avg_1min']:.1f}, {tp['env_machine']['date']}).")
        if "m0" in tp.get("env_like", {}):
            notes.append("Fixed steps are refused for M0 (ValueError); its env-like rows are measured with the guard "
                         "lifted, to show why (divergence on the valve contacts; docs/performance.md).")
    if gr:
        t = gr["timings"]
        notes.append(f"Gradients measured at {gr['machine']['date']} on {gr['machine']['cpu']} (load "
                     f"{gr['machine']['load_avg_1min']:.1f}), not with the rest of this summary: compare its ratios, "
                     "not its absolute times, with the other sections. The W-method ros34pw2 holds its Jacobian "
                     "for AD; the derivative work (replayed steps, kept checkpoints, kernels per tangent step): docs/performance.md.")
    if tp:
        notes.append("The CVODES loop rates are measured once per model in the throughput run and are as noisy as the "
                     "machine: compare them with the single-run CVODES medians of the head-to-head above.")
    if notes:
        L += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    if not runs:
        L += ["", "Summary rebuilt from the JSON files (`--summary-only`); logs: bench/results/*.log."]
    L += ["", "Runs: " + ", ".join(f"{r['name']} ({'skipped' if 'skipped' in r else 'exit ' + str(r.get('returncode'))}"
                                    + (f", {r['wall_s']:.0f} s" if 'wall_s' in r else '') + ")" for r in runs), ""]  # fmt: skip
    return "\n".join(L)


def _policy_targets(path) -> list[str]:
    """The learned-policy target (`training.benchmark.TARGET`) per seed of the recipe run, from the
    stored benchmark (`epcjax benchmark-policies --recipe-run ...`): the paired tables and one row
    per seed and setting, met / not met."""
    import json

    if not path.exists():
        return []
    from training.benchmark import paired_markdown

    res = json.loads(path.read_text())
    pair = res.get("paired") or {}
    L = ["## Targets: learned valve policies against SMC3 (`rl/benchmark-recipe/policies.json`)", "",
         "Target: a policy trained from scratch meets all 18 entries on >= 14 of 16 held-out plants, chi >= 1.3 and "
         "above SMC3's by >= 3 standard errors (paired), <= 70 % of SMC3's actuations, <= 110 % of its air; on >= 4 "
         "of 5 seeds.", "", paired_markdown(pair).strip(), ""]  # fmt: skip
    for sname, rows in pair.items():
        seeds = {n: r for n, r in rows.items() if n.startswith("seed")}
        met = sum(r["target"]["all"] for r in seeds.values())
        L.append(f"- {sname}: the target met by {met} of {len(seeds)} seeds "
                 f"({'**met**' if met >= 4 and len(seeds) >= 5 else '**NOT met**'}).")
    return L + [""]


def _env_and_compile_targets(ep, ct, tp, bm=None) -> list[str]:
    """One table of the M0 env, batch and derivative-compile targets: the peer, the figure, the
    ratio and met / not met."""
    rows = []
    if ep:
        base = next(r for r in ep["rows"] if r["run"] == ep["base"])
        peer = f"CVODES env loop at {base['tol']:g}: {base['env_steps_per_s']:.0f} env steps/s"
        for r in ep["rows"]:
            if r["tol"] != 1e-4 or r["kind"] == "cvodes" or "noqueue" in r["run"]:  # the vmapped loops: a side row
                continue
            if r["kind"] == "single":
                rows.append(("a single M0 env >= 1x the CVODES env loop", peer, f"{r['env_steps_per_s']:.0f} env steps/s",
                             r["ratio_vs_cvodes"], 1.0))  # fmt: skip
            elif r["batch"] >= 256:
                rows.append((f"make_vec M0 at {r['batch']} envs >= 10x the CVODES env loop", peer,
                             f"{r['env_steps_per_s']:.0f} env steps/s (x_pst error {r['x_pst_max_um']:.1f} um; "
                             f"{r.get('ratio_vs_matched_cvodes', float('nan')):.2f}x the loop as accurate)",
                             r["ratio_vs_cvodes"], 10.0))  # fmt: skip
    if bm:  # side by side, round-robin (bench/batch_m0.py); else the throughput run's row
        r = bm["ratio_vs_cvodes"]
        best = "epcjax_batch"
        acc = ""
        if bm.get("matched_cvodes"):  # median of the per-round ratios, from the rounds' walls
            w, m = bm["walls"], bm["matched_cvodes"]
            ratios = [(bm["batch"] / a) / (bm["loop"] / c) for a, c in zip(w[best], w[m])]
            acc = f"; {statistics.median(ratios):.2f}x the loop as accurate ({m})"
        lapack = bm["runs_per_s"].get("epcjax_batch_lapack")
        how = f", {bm['arrow']['batch_speedup']:.2f}x LAPACK's inverse ({lapack:.3g})" if lapack else ""
        rows.append((f"vmapped M0, {bm['batch']} lanes >= 10x a CVODES loop of solves",
                     f"CVODES loop at {bm['base'].split('@')[1]}: {bm['runs_per_s'][bm['base']]:.3g} runs/s",
                     f"{bm['runs_per_s'][best]:.3g} runs/s{how} (lane error "
                     f"{bm['lane_error'][best]['max']:.1e}{acc})", r[best], 10.0))  # fmt: skip
    elif tp and "m0" in tp.get("models", {}):
        e = tp["models"]["m0"]
        best = max((r for x in e["epcjax"].values() for r in x["rows"] if r["batch"] == 256),
                   key=lambda r: r["ratio_to_cvodes_loop"], default=None)  # fmt: skip
        if best:
            rows.append(("vmapped M0, 256 lanes >= 10x a CVODES loop of 256 solves",
                         f"CVODES loop: {e['cvodes_loop']['runs_per_s']:.3g} runs/s",
                         f"{best['runs_per_s']:.3g} runs/s ({tp['machine']['date']})", best["ratio_to_cvodes_loop"], 10.0))
    if ct:
        for r in ct["entries"]:
            if "first_process" not in r:
                continue
            a, b = r["first_process"], r["second_process"]
            if r["what"] in ("sensitivity", "gradient", "jacfwd", "grad"):  # the default solver's
                rows.append((f"first compile <= 15 s: {r['entry']}", "-", f"{a['compile_s']:.1f} s", None,
                             a["compile_s"] <= 15.0))  # fmt: skip
            rows.append((f"nothing compiled in a second process: {r['entry']}", "-",
                         f"{b['compiled']:.0f} compiled, {b['loaded']:.0f} loaded; waits {b['compile_s']:.1f} s", None,
                         b["compiled"] == 0))  # fmt: skip
    if not rows:
        return []
    L = ["## Targets: the M0 env, batch M0 and derivative compile time", "",
         "| target | peer | figure | ratio | status |", "|---|---|---|---|---|"]
    for name, peer, fig, ratio, need in rows:
        met = need if isinstance(need, bool) else ratio >= need
        L.append(f"| {name} | {peer} | {fig} | {'-' if ratio is None else f'{ratio:.2f}x'} | "
                 f"{'**met**' if met else '**NOT met**'} |")
    return L + [""]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--full", action="store_true", help="every benchmark at its full defaults (hours here)")
    ap.add_argument("--skip", nargs="*", default=[])
    ap.add_argument("--summary-only", action="store_true")
    args = ap.parse_args(argv)
    RESULTS.mkdir(parents=True, exist_ok=True)
    runs = []
    if not args.summary_only:
        for name, extra in BENCHES.items():
            if name in args.skip:
                runs.append({"name": name, "skipped": "--skip"})
                continue
            runs.append(run(name, QUICK[name] if args.quick else FULL[name] if args.full else extra))
    (RESULTS / "SUMMARY.md").write_text(summary(runs))
    print((RESULTS / "SUMMARY.md").read_text())


if __name__ == "__main__":
    main()

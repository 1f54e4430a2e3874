"""Benchmark: compile time, wall time, steps and real-time factor of M0, M1, M2 on `clutching`.

    python bench/solve.py [--repeats 5]

Side by side in one process: for each model and solver configuration (the default Rodas5P at
rtol 1e-6, Kvaerno5 + Newton at 1e-6, and Rodas5P at the thesis' rtol 1e-8) the first call
(compilation + run), the median of repeated calls, the solver's step counts and the real-time
factor wall / simulated time (the thesis: 35.8, 12.6, 8.6 for M0, M1, M2 with MATLAB ode15s at
rtol 1e-8, on a 2015 PC), and the error against a Kvaerno5 + Newton rtol = atol = 1e-9 reference
(the largest |y - y_ref| / state scale over the output grid). Writes bench/results/solve.json
and bench/results/solve.md.
"""

from __future__ import annotations

import argparse

import numpy as np

import epcjax
from _common import machine, timed, write

THESIS_RTF = {"m0": 35.8, "m1": 12.6, "m2": 8.6}
CONFIGS = (("rodas5p", 1e-6), ("kvaerno5", 1e-6), ("rodas5p", 1e-8))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    rows = []
    for name in ("m0", "m1", "m2"):
        model = epcjax.make_model(name)
        ys = []
        for solver, rtol in CONFIGS:
            cfg = epcjax.SolverConfig(solver=solver, rtol=rtol, atol=rtol)

            def run():
                tr = epcjax.simulate(model, "clutching", n_save=1401, config=cfg)
                tr.y.block_until_ready()
                return tr

            first, median, tr = timed(run, args.repeats)
            t1 = float(tr.t[-1])
            rows.append({"model": name, "solver": solver, "rtol": rtol, "first_call_s": first,
                         "compile_s_est": first - median, "median_s": median, "steps": int(tr.num_steps),
                         "accepted": int(tr.num_accepted), "rejected": int(tr.num_rejected),
                         "real_time_factor": median / t1, "thesis_real_time_factor": THESIS_RTF[name]})  # fmt: skip
            ys.append(np.asarray(tr.y))
        # the reference after the timed runs, so that their first calls include their compilation
        ref_cfg = epcjax.SolverConfig(solver="kvaerno5", rtol=1e-9, atol=1e-9)
        ref = np.asarray(epcjax.simulate(model, "clutching", n_save=1401, config=ref_cfg).y)
        for r, y in zip(rows[-len(CONFIGS):], ys):
            r["max_scaled_error_vs_kvaerno5_1e-9"] = float(np.max(np.abs((y - ref) / np.asarray(model.state_scale))))
            print(r, flush=True)
    payload = {"machine": machine(), "scenario": "clutching", "atol": "= rtol (scaled states)",
               "repeats": args.repeats, "runs": rows}  # fmt: skip
    m = payload["machine"]
    lines = [f"Solve benchmark, `clutching` (1.4 s), rtol = atol (scaled states); median of {args.repeats}; "
             f"{m['cpu']}, {m['cores']} cores, jax {m['jax']}, load {m['load_avg_1min']}, {m['date']}.", "",
             "| model | solver | rtol | first call [s] | median [s] | steps (rejected) | real-time factor | thesis RTF (ode15s, rtol 1e-8) | max error / scale vs Kvaerno5 1e-9 |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['model'].upper()} | {r['solver']} | {r['rtol']:g} | {r['first_call_s']:.1f} | {r['median_s']:.3f} "
                     f"| {r['steps']} ({r['rejected']}) | {r['real_time_factor']:.3f} | {r['thesis_real_time_factor']} "
                     f"| {r['max_scaled_error_vs_kvaerno5_1e-9']:.1e} |")  # fmt: skip
    write("solve", payload, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()

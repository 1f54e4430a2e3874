"""Benchmark: compile time, wall time, steps and real-time factor of M0, M1, M2 on `clutching`.

    python bench/solve.py [--repeats 5]

Side by side in one process: for each model the first call (compilation + run) and the median
of repeated calls, the solver's step counts and the real-time factor wall / simulated time (the
thesis: 35.8, 12.6, 8.6 for M0, M1, M2 with MATLAB ode15s at rtol 1e-8). Writes
bench/results/solve.json and bench/results/solve.md.
"""

from __future__ import annotations

import argparse

import epcjax
from _common import machine, timed, write

THESIS_RTF = {"m0": 35.8, "m1": 12.6, "m2": 8.6}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rtol", type=float, default=1e-6)
    args = ap.parse_args()
    cfg = epcjax.SolverConfig(rtol=args.rtol, atol=args.rtol)
    rows = {}
    for name in ("m0", "m1", "m2"):
        model = epcjax.make_model(name)

        def run():
            tr = epcjax.simulate(model, "clutching", n_save=1401, config=cfg)
            tr.y.block_until_ready()
            return tr

        first, median, tr = timed(run, args.repeats)
        t1 = float(tr.t[-1])
        rows[name] = {"first_call_s": first, "compile_s_est": first - median, "median_s": median,
                      "steps": int(tr.num_steps), "accepted": int(tr.num_accepted), "rejected": int(tr.num_rejected),
                      "real_time_factor": median / t1, "thesis_real_time_factor": THESIS_RTF[name]}  # fmt: skip
    payload = {"machine": machine(), "scenario": "clutching", "solver": cfg.solver, "root_finder": cfg.root_finder,
               "rtol": args.rtol, "atol": args.rtol, "repeats": args.repeats, "models": rows}  # fmt: skip
    m = payload["machine"]
    lines = [f"Solve benchmark, `clutching` (1.4 s), {cfg.solver} + {cfg.root_finder}, rtol = atol = {args.rtol} "
             f"(scaled states); median of {args.repeats}; {m['cpu']}, {m['cores']} cores, jax {m['jax']}, "
             f"load {m['load_avg_1min']}, {m['date']}.", "",
             "| model | first call [s] | median [s] | steps (rejected) | real-time factor | thesis RTF (ode15s, rtol 1e-8) |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for name, r in rows.items():
        lines.append(f"| {name.upper()} | {r['first_call_s']:.1f} | {r['median_s']:.3f} | {r['steps']} ({r['rejected']}) "
                     f"| {r['real_time_factor']:.2f} | {r['thesis_real_time_factor']} |")  # fmt: skip
    write("solve", payload, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()

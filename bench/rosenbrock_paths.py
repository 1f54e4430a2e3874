"""Rodas5P in `diffrax.diffeqsolve` against the fused loop, per step, on M0, M1 and M2.

    python bench/rosenbrock_paths.py [--rounds 5] [--t1 0.3]

Both paths run the same solver object and the same step-size controller. Checked first: with the
fused loop's save-window cap lifted (``StepControl(save_window=64)``) they take the same steps and
agree to round-off. Timed: the default configurations (the fused loop with its default window of
8 output times per step, which caps a few steps), per step, round-robin in one process (medians
over ``--rounds``, after one compile-and-run call each); the ratio is the cost of diffrax's
general-purpose loop per step. Writes bench/results/rosenbrock_paths.{json,md}.
"""

from __future__ import annotations

import argparse
import statistics
import time

from _common import machine, write

import epcjax  # noqa: E402  (float64)
import numpy as np  # noqa: E402
from epcjax.solvers import StepControl  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--t1", type=float, default=0.3, help="horizon of the clutching scenario [s]")
    args = ap.parse_args(argv)
    wide = StepControl(save_window=64)  # no save-window cap: both paths take the same steps
    rows = []
    for name in ("m2", "m1", "m0"):
        m = epcjax.make_model(name)
        same = {k: epcjax.simulate(m, "clutching", t1=args.t1, n_save=41, config=cfg) for k, cfg in
                (("fused", epcjax.SolverConfig(step_control=wide)),
                 ("diffeqsolve", epcjax.SolverConfig(step_control=wide, adjoint="direct")))}  # fmt: skip
        if int(same["fused"].num_steps) != int(same["diffeqsolve"].num_steps):
            raise RuntimeError(f"{name}: the two paths took different steps")
        diff = float(np.max(np.abs(np.asarray(same["fused"].y - same["diffeqsolve"].y) / m.state_scale)))
        runs = {"fused": epcjax.SolverConfig(), "diffeqsolve": epcjax.SolverConfig(adjoint="direct")}

        def run(cfg):
            tr = epcjax.simulate(m, "clutching", t1=args.t1, n_save=41, config=cfg)
            tr.y.block_until_ready()
            return tr

        first, out = {}, {}
        for k, cfg in runs.items():
            t = time.perf_counter()
            out[k] = run(cfg)
            first[k] = time.perf_counter() - t
        walls = {k: [] for k in runs}
        for _ in range(args.rounds):
            for k, cfg in runs.items():
                t = time.perf_counter()
                run(cfg)
                walls[k].append(time.perf_counter() - t)
        steps = {k: int(out[k].num_steps) for k in runs}
        med = {k: statistics.median(v) for k, v in walls.items()}
        us = {k: 1e6 * med[k] / steps[k] for k in runs}
        rows.append(dict(model=name, steps=int(same["fused"].num_steps), timed_steps=steps, fused_s=med["fused"],
                         diffeqsolve_s=med["diffeqsolve"], fused_us_per_step=us["fused"],
                         diffeqsolve_us_per_step=us["diffeqsolve"], ratio=us["diffeqsolve"] / us["fused"],
                         first_call_s=first, max_scaled_difference=diff))
    lines = ["# Rodas5P: diffeqsolve against the fused loop (bench/rosenbrock_paths.py)", "",
             f"Clutching to t1 = {args.t1} s, rtol = atol = 1e-6, the same solver object and controller on both "
             f"paths. Same steps with the save-window cap lifted (the step count and the max scaled difference "
             f"below); timed with the default configurations, per step, medians of {args.rounds} round-robin runs.", "",
             "| model | same steps | max scaled difference | fused [us/step] (steps) | diffeqsolve [us/step] (steps) "
             "| diffeqsolve / fused per step |", "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        ts = r["timed_steps"]
        lines.append(f"| {r['model'].upper()} | {r['steps']} | {r['max_scaled_difference']:.1e} | "
                     f"{r['fused_us_per_step']:.1f} ({ts['fused']}) | {r['diffeqsolve_us_per_step']:.1f} "
                     f"({ts['diffeqsolve']}) | {r['ratio']:.2f} |")
    write("rosenbrock_paths", dict(machine=machine(), rounds=args.rounds, t1=args.t1, rows=rows), "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()

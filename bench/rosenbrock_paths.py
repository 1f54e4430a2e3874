"""Rodas5P in `diffrax.diffeqsolve` against the fused loop, per step, on M0, M1 and M2.

    python bench/rosenbrock_paths.py [--rounds 5] [--t1 0.3]

Both paths run the same solver object and the same step-size controller, so they take the same
steps (checked: the step counts must agree); the ratio of wall times is the cost of diffrax's
general-purpose loop per step. Timed round-robin in one process (medians over ``--rounds``),
after one compile-and-run call each. Writes bench/results/rosenbrock_paths.{json,md}.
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
        fused_cfg = epcjax.SolverConfig(step_control=wide)
        diffrax_cfg = epcjax.SolverConfig(step_control=wide, adjoint="direct")
        runs = {"fused": fused_cfg, "diffeqsolve": diffrax_cfg}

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
        if steps["fused"] != steps["diffeqsolve"]:
            raise RuntimeError(f"{name}: the two paths took different steps {steps}")
        med = {k: statistics.median(v) for k, v in walls.items()}
        diff = float(np.max(np.abs(np.asarray(out["fused"].y - out["diffeqsolve"].y) / m.state_scale)))
        rows.append(dict(model=name, steps=steps["fused"], fused_s=med["fused"], diffeqsolve_s=med["diffeqsolve"],
                         fused_us_per_step=1e6 * med["fused"] / steps["fused"],
                         diffeqsolve_us_per_step=1e6 * med["diffeqsolve"] / steps["fused"],
                         ratio=med["diffeqsolve"] / med["fused"], first_call_s=first, max_scaled_difference=diff))
    lines = ["# Rodas5P: diffeqsolve against the fused loop (bench/rosenbrock_paths.py)", "",
             f"Clutching to t1 = {args.t1} s, rtol = atol = 1e-6, the same solver object and controller on both "
             f"paths (same steps); medians of {args.rounds} round-robin runs.", "",
             "| model | steps | fused [us/step] | diffeqsolve [us/step] | diffeqsolve / fused | max scaled difference |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['model'].upper()} | {r['steps']} | {r['fused_us_per_step']:.1f} | "
                     f"{r['diffeqsolve_us_per_step']:.1f} | {r['ratio']:.2f} | {r['max_scaled_difference']:.1e} |")
    write("rosenbrock_paths", dict(machine=machine(), rounds=args.rounds, t1=args.t1, rows=rows), "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()

"""Per-step cost of the vector env's two auto-reset modes: `envs.vector.ClutchVectorEnv` with
``autoreset_mode="next_step"`` (the default) against ``"same_step"``, same compiled step.

    python bench/vector_autoreset.py [--steps 100] [--rounds 10]

For each setting, one env per mode (same seeds, same random actions), warmed up, then
``rounds`` x ``steps`` calls of ``step``, the two modes alternating call by call (the machine is
shared: both see the same load); the median wall time per call, through the Gymnasium API (numpy
in and out), and the median of the per-pair ratios. Short jittered episodes make resets
frequent. Both modes run one compiled step (`envs.vector.vector_step`: NEXT_STEP's masked select
of the held-back episodes is inside it). Writes bench/results/vector_autoreset.json and .md.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

import epcjax  # noqa: F401  (float64)
from _common import machine, write
from envs.vector import ClutchVectorEnv

SETTINGS = [  # (label, num_envs, env keywords)
    ("M2 sigma RK4, 20-step episodes", 16, dict(model="m2", episode_steps=20, length_jitter=10)),
    ("M2 sigma RK4, 20-step episodes", 256, dict(model="m2", episode_steps=20, length_jitter=10)),
    ("M2 sigma RK4, 300-step episodes", 256, dict(model="m2", length_jitter=100)),
]


def _call(env, a, stats):
    t = time.perf_counter()
    info = env.step(a)[-1]
    dt = time.perf_counter() - t
    if "autoreset" in info:
        stats["calls_with_reset"] += bool(info["autoreset"].any())
    stats["calls"] += 1
    return dt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=10)
    args = ap.parse_args()
    rows = []
    for label, n, kw in SETTINGS:
        envs = {m: ClutchVectorEnv(num_envs=n, autoreset_mode=m, **kw) for m in ("same_step", "next_step")}
        rng = np.random.default_rng(0)
        acts = rng.uniform(-1, 1, (args.steps, n, 1))
        per = {m: [] for m in envs}
        stats = {m: {"calls": 0, "calls_with_reset": 0} for m in envs}
        for m, e in envs.items():
            e.reset(seed=0)
            for a in acts[:20]:  # compile + warm-up
                _call(e, a, {"calls": 0, "calls_with_reset": 0})
        for _ in range(args.rounds):
            for a in acts:
                for m, e in envs.items():
                    per[m].append(_call(e, a, stats[m]))
        same, nxt = statistics.median(per["same_step"]), statistics.median(per["next_step"])
        pair = statistics.median(b / a for a, b in zip(per["same_step"], per["next_step"]))
        rows.append({"setting": label, "num_envs": n, "same_step_us": same * 1e6, "next_step_us": nxt * 1e6,
                     "ratio_of_medians": nxt / same, "median_pair_ratio": pair,
                     "next_step_calls_with_a_reset": stats["next_step"]["calls_with_reset"]
                     / stats["next_step"]["calls"]})  # fmt: skip
        print(rows[-1])
    lines = ["# Vector env: per-step cost of NEXT_STEP vs SAME_STEP auto-reset", "",
             f"`python bench/vector_autoreset.py --steps {args.steps} --rounds {args.rounds}`; wall time per "
             "`ClutchVectorEnv.step` call (Gymnasium API, numpy in and out), the modes alternating call by "
             "call; medians over the calls.", "",
             "| setting | num_envs | SAME_STEP [us/call] | NEXT_STEP [us/call] | NEXT/SAME (medians) | "
             "NEXT/SAME (median of pairs) | NEXT_STEP calls with a reset |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['setting']} | {r['num_envs']} | {r['same_step_us']:.0f} | {r['next_step_us']:.0f} | "
                     f"{r['ratio_of_medians']:.2f} | {r['median_pair_ratio']:.2f} | "
                     f"{100 * r['next_step_calls_with_a_reset']:.0f} % |")  # fmt: skip
    write("vector_autoreset", {"machine": machine(), "steps": args.steps, "rounds": args.rounds, "rows": rows},
          "\n".join(lines) + "\n")  # fmt: skip


if __name__ == "__main__":
    main()

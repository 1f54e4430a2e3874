"""PPO on the M1 training env with time limits treated as terminal (rejax's PPO, ``done =
terminated | truncated``) against bootstrapped (`training.timelimit_ppo.TimeLimitPPO`, the
default of `training.ppo.train_ppo`), side by side with the same seeds.

    python bench/ppo_truncation.py [--steps 262144] [--chunk 16384] [--seeds 0 1] [--eval-episodes 16]

Each run: ``train_ppo("epcjax/ClutchM1-v0", ...)`` with the default PPO settings and env
(`training.configs.train_config`), evaluated after every chunk on ``eval_episodes`` held-out
300-step episodes (the same episodes for both variants of a seed). The runs alternate between
the variants (the machine is shared). Summaries per run: the last evaluation, the mean of the
last quarter of the evaluations and the mean over all evaluations (area under the curve);
paired differences bootstrapped - terminal per seed.

Writes bench/results/ppo_truncation.json, .md and .png (the evaluation-return curves).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import epcjax  # noqa: F401  (float64)
from _common import RESULTS, machine, write
from training.ppo import train_ppo

VARIANTS = {"terminal": False, "bootstrapped": True}  # name -> bootstrap_truncated


def _summary(log: list[dict]) -> dict:
    r = np.array([row["eval_return_mean"] for row in log])
    q = max(1, len(r) // 4)
    return {"last": float(r[-1]), "last_quarter_mean": float(r[-q:].mean()), "all_mean": float(r.mean()),
            "best": float(r.max())}  # fmt: skip


def _plot(runs: list[dict], path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    seeds = sorted({r["seed"] for r in runs})
    for r in runs:
        x = [row["env_steps"] / 1e3 for row in r["log"]]
        m = np.array([row["eval_return_mean"] for row in r["log"]])
        ax.plot(x, m, ls="-" if r["variant"] == "bootstrapped" else "--", color=colours[seeds.index(r["seed"])],
                marker="o", ms=3, label=f"seed {r['seed']}, {r['variant']}")  # fmt: skip
    ax.set_xlabel("env steps [k]")
    ax.set_ylabel("evaluation return (mean of held-out episodes)")
    ax.set_title("PPO on M1: time limit as terminal (dashed) vs bootstrapped (solid)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=262_144)
    ap.add_argument("--chunk", type=int, default=16_384)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--eval-episodes", type=int, default=16)
    args = ap.parse_args()
    runs = []
    for seed in args.seeds:
        for name, boot in VARIANTS.items():
            t = time.perf_counter()
            res = train_ppo("epcjax/ClutchM1-v0", total_timesteps=args.steps, chunk_steps=args.chunk, seed=seed,
                            eval_episodes=args.eval_episodes, progress=False, bootstrap_truncated=boot)  # fmt: skip
            runs.append({"seed": seed, "variant": name, "bootstrap_truncated": boot,
                         "wall_s": time.perf_counter() - t, "compile_s": res["compile_s"], "log": res["log"],
                         **_summary(res["log"])})  # fmt: skip
            print(f"seed {seed} {name}: last {runs[-1]['last']:.1f}, last quarter {runs[-1]['last_quarter_mean']:.1f}, "
                  f"all {runs[-1]['all_mean']:.1f} ({runs[-1]['wall_s']:.0f} s)", flush=True)  # fmt: skip
    pairs = []
    for seed in args.seeds:
        a, b = (next(r for r in runs if r["seed"] == seed and r["variant"] == v) for v in ("terminal", "bootstrapped"))
        pairs.append({"seed": seed, **{k: b[k] - a[k] for k in ("last", "last_quarter_mean", "all_mean", "best")}})
    png = RESULTS / "ppo_truncation.png"
    RESULTS.mkdir(parents=True, exist_ok=True)
    _plot(runs, png)
    lines = ["# PPO on M1: time limit as terminal vs bootstrapped", "",
             f"`python bench/ppo_truncation.py --steps {args.steps} --chunk {args.chunk} --seeds "
             f"{' '.join(map(str, args.seeds))} --eval-episodes {args.eval_episodes}`: "
             "`train_ppo(\"epcjax/ClutchM1-v0\")` "
             "with the default settings; evaluation return = mean over the held-out episodes (300 steps each) of the "
             "deterministic policy after each chunk. terminal: rejax's PPO (`done = terminated | truncated`); "
             "bootstrapped: `TimeLimitPPO` (a truncated step's target includes gamma V(final obs)).", "",
             "| seed | variant | last eval | mean of last quarter | mean of all evals | best | wall [s] |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in runs:
        lines.append(f"| {r['seed']} | {r['variant']} | {r['last']:.1f} | {r['last_quarter_mean']:.1f} | "
                     f"{r['all_mean']:.1f} | {r['best']:.1f} | {r['wall_s']:.0f} |")  # fmt: skip
    lines += ["", "Paired differences, bootstrapped - terminal (positive: bootstrapped better):", "",
              "| seed | last eval | mean of last quarter | mean of all evals | best |", "|---|---|---|---|---|"]
    for p in pairs:
        lines.append(f"| {p['seed']} | {p['last']:+.1f} | {p['last_quarter_mean']:+.1f} | {p['all_mean']:+.1f} | "
                     f"{p['best']:+.1f} |")  # fmt: skip
    lines += ["", "Curves: [ppo_truncation.png](ppo_truncation.png)."]
    write("ppo_truncation", {"machine": machine(), "args": vars(args), "runs": runs, "paired": pairs},
          "\n".join(lines) + "\n")  # fmt: skip


if __name__ == "__main__":
    main()

"""Returns on the M1 training env: SMC (Table 5.1's SMC3 tuning through the same ``"flow"``
action) against the learned policies, and the training wall time at which each training log
first reached SMC's return.

``python -m training.returns [--episodes 32] [--out bench/results/rl]`` writes
``returns.json``, ``returns.md`` and ``docs/img/rl-learning-curves.png``. The episodes: the PPO training env of M1
(`training.configs.train_config`, fixed 300 intervals = 1.5 s, the random reference family), PRNG keys
``split(PRNGKey(20000), episodes)`` (held out: training uses seeds < 100, its evaluation
10000 + seed). The training logs' evaluations used 8 other episodes of the same family, so the
"time to reach" compares a log's 8-episode mean with SMC's mean over these episodes.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import jax
import numpy as np

from epcjax.io import dumps

RUNS = {"PPO (seed 0)": "bench/results/rl/ppo-m1", "PPO (seed 1)": "bench/results/rl/ppo-m1-seed1",
        "APG on M1": "bench/results/rl/apg-m1", "APG on M1 (h=10)": "bench/results/rl/apg-m1-h10", "APG on M2": "bench/results/rl/apg-m2"}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--out", default="bench/results/rl")
    ap.add_argument("--img", default="docs/img", help="where rl-learning-curves.png goes")
    args = ap.parse_args(argv)
    import epcjax  # noqa: F401

    from envs.gym_env import build

    from .baselines import smc_policy
    from .configs import train_config
    from .evaluate import ObsPolicy, eval_return
    from .policy import load

    kw = train_config("m1")
    kw.pop("length_jitter", None)
    core, params = build("m1", **kw)
    keys = jax.random.split(jax.random.PRNGKey(20_000), args.episodes)
    res = {"env": {k: repr(v) for k, v in kw.items()}, "episodes": args.episodes, "returns": {}}
    r = eval_return(core, params, smc_policy(core, params, name="SMC3"), keys)
    res["returns"]["SMC3"] = {"mean": float(np.mean(r)), "std": float(np.std(r))}
    smc = float(np.mean(r))
    print("SMC3", res["returns"]["SMC3"], flush=True)
    for name, d in RUNS.items():
        d = Path(d)
        if not (d / "best").exists():
            continue
        pol, meta = load(d / "best")
        r = eval_return(core, params, ObsPolicy(pol), keys)
        row = {"mean": float(np.mean(r)), "std": float(np.std(r)), "checkpoint": str(d / "best")}
        rows = list(csv.DictReader(open(d / "log.csv")))
        hit = [x for x in rows if x["eval_return_mean"] not in ("", "nan") and float(x["eval_return_mean"]) >= smc]
        row["reached_smc_at"] = ({"env_steps": int(hit[0]["env_steps"]), "wall_s": float(hit[0]["wall_s"])}
                                 if hit else None)  # fmt: skip
        final = rows[-1]
        row["training"] = {"env_steps": int(final["env_steps"]), "wall_s": float(final["wall_s"]),
                           "best_log_return": max(float(x["eval_return_mean"]) for x in rows
                                                  if x["eval_return_mean"] not in ("", "nan"))}  # fmt: skip
        res["returns"][name] = row
        print(name, row, flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "returns.json").write_text(dumps(res, indent=2))
    lines = ["# Returns on the M1 training env (300 x 5 ms, random reference family)", "",
             f"`python -m training.returns`: mean ± std over {args.episodes} held-out episodes; SMC3 through the "
             "same `flow` action (full-state feedback).", "",
             "| policy | return | training (env steps, wall) | log reached SMC3 at |", "|---|---|---|---|"]  # fmt: skip
    for name, row in res["returns"].items():
        tr = row.get("training")
        trs = f"{tr['env_steps']:,} steps, {tr['wall_s']:.0f} s" if tr else "-"
        hit = row.get("reached_smc_at")
        hs = f"{hit['env_steps']:,} steps, {hit['wall_s']:.0f} s" if hit else ("not reached" if tr else "-")
        lines.append(f"| {name} | {row['mean']:.1f} ± {row['std']:.1f} | {trs} | {hs} |")
    (out / "returns.md").write_text("\n".join(lines) + "\n")
    from .plots import compare_curves

    compare_curves({name: Path(d) / "log.csv" for name, d in RUNS.items()}, Path(args.img) / "rl-learning-curves.png",
                   smc_return=smc, title="M1 training env: evaluation return during training")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The training recipes side by side: every seed's validation curve and held-out result.

    python bench/recipe_pilots.py [--run NAME=TRAIN_DIR[:BENCH_DIR] ...] [--out DIR]

Reads what `epcjax train --recipe` and `epcjax benchmark-policies --recipe-run` wrote (the run's
``summary.json``, each seed's ``log.csv``; the benchmark's ``policies.json``, its randomised
setting without noise) and writes ``OUT/summary.json``, ``OUT/summary.md`` (per recipe and seed:
the selected policy's stage and env steps, its validation score, and on the held-out plants chi
with undefined counted 0, the plants where chi is defined, chi minus SMC3's with its standard
error, the actuation and air ratios, the plants meeting all 18 entries and the entries failed
most; then each criterion of the target, `training.benchmark.TARGET`, against the best seed of
each recipe) and ``OUT/curves.png`` (validation score against env steps, one line per seed, the
selected policy marked; the held-out chi of every seed beside SMC3's and the target's chi), and,
from benchmark runs (``--budget``, repeatable; the longer-M0 pilot's, which has every controller,
and the overshoot pilot's), where chi goes on the nominal plant: the weighted squares of (5.31)
split into times, overshoots and eps2, and the chi of every index at its best over those
policies. Nothing is run: it only reads, so it can run beside training.

Default runs: the shipped ``m0-pwm`` (bench/results/rl/recipe-m0-pwm, benchmarked in
bench/results/rl/benchmark-recipe-noise0) and every pilot of bench/results/rl/recipe-pilots that
has a ``benchmark/`` folder.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RL = ROOT / "bench" / "results" / "rl"
PILOTS = RL / "recipe-pilots"
# the benchmark runs of the chi budget: the longer-M0 pilot's has every controller beside its seeds
BUDGET_FROM = [PILOTS / "m0-long" / "benchmark", PILOTS / "m0-overshoot" / "benchmark"]


def default_runs() -> dict[str, tuple[Path, Path]]:
    runs = {"m0-pwm (shipped)": (RL / "recipe-m0-pwm", RL / "benchmark-recipe-noise0")}
    for d in sorted(PILOTS.iterdir()):
        if (d / "benchmark" / "policies.json").exists():
            runs[d.name] = (d, d / "benchmark")
    return runs


def _shown(path: Path) -> str:
    """A path relative to the repository where it lies inside it (the result files move with it)."""
    path = path.resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def _float(s: str) -> float:
    try:
        return float(s)
    except ValueError:
        return math.nan


def read_log(path: Path) -> list[dict]:
    """The validation rows of one seed's log.csv: stage, env_steps, val_score (NaN rows dropped)."""
    with path.open() as f:
        rows = [dict(stage=r["stage"], env_steps=int(r["env_steps"]), val_score=_float(r["val_score"]))
                for r in csv.DictReader(f)]  # fmt: skip
    return [r for r in rows if math.isfinite(r["val_score"])]


def noise_free_setting(bench: dict, bench_dir: Path) -> str:
    """The benchmark's setting on randomised plants without sensor noise (its name depends on how
    many noise levels the run had); ValueError naming the run's settings if it has none."""
    for name, st in bench["settings"].items():
        if st["randomize"] > 0 and st["noise"] == 0 and name in bench["paired"]:
            return name
    found = {n: (st["randomize"], st["noise"]) for n, st in bench["settings"].items()}
    raise ValueError(f"{bench_dir / 'policies.json'} has no randomised setting without noise "
                     f"(randomize, noise: {found}); benchmark with --noise 0")  # fmt: skip


def read_run(train_dir: Path, bench_dir: Path) -> dict:
    """One recipe run: per seed the validation curve, the selection and the paired benchmark entry."""
    summary = json.loads((train_dir / "summary.json").read_text())
    bench = json.loads((bench_dir / "policies.json").read_text())
    setting = noise_free_setting(bench, bench_dir)
    paired = bench["paired"][setting]
    seeds = {}
    for s in sorted(summary, key=int):
        seed_dir = train_dir / f"seed-{s}"
        best = summary[s]["best"]
        seeds[s] = {"curve": read_log(seed_dir / "log.csv"), "selected": {k: best[k] for k in
                    ("stage", "chunk", "env_steps", "score")}, "heldout": paired[f"seed {s}"]}  # fmt: skip
    return {"train_dir": _shown(train_dir), "bench_dir": _shown(bench_dir), "setting": setting,
            "plants": bench["settings"][setting]["members"], "held_out_keys": bench["held_out_keys"],
            "integrator": bench["integrator"], "smc3": paired["SMC3"], "seeds": seeds}  # fmt: skip


def chi_budget(bench_dirs: list[Path]) -> dict:
    """Where chi (5.31) goes on the nominal plant: per policy of the benchmark runs, the weighted
    squares 1/chi^2 = sum w_i index_i^2 split into the times (T), the overshoots s1..s6 [%] and
    the two eps2 [%]; and the chi of a composite that takes every index at its best over all those
    policies (what no single one of them reaches). With several runs a policy is named ``NAME
    (RUN)``, RUN the folder that holds the run's ``benchmark/``."""
    from epcjax.control.indices import ENGAGE_S_NAMES, INDEX_NAMES, WEIGHTS, chi

    rows, best = {}, {}
    for bench_dir in bench_dirs:
        bench = json.loads((bench_dir / "policies.json").read_text())
        for name, pol in bench["policies"].items():
            m = pol["nominal"]["members"][0]
            parts, undefined = {"T": 0.0, "s": 0.0, "eps2": 0.0}, []
            for k in INDEX_NAMES:
                if m[k] is None or not math.isfinite(m[k]):  # a transition never completed: chi undefined
                    undefined.append(k)
                    continue
                group = "s" if k in ENGAGE_S_NAMES else "eps2" if k.startswith("eps2") else "T"
                parts[group] += WEIGHTS[k] * m[k] ** 2
                best[k] = min(best.get(k, math.inf), m[k])
            label = f"{name} ({bench_dir.resolve().parent.name})" if len(bench_dirs) > 1 else name
            rows[label] = {**parts, "undefined": undefined, "chi": math.nan if undefined else chi(m)}
    composite = chi(best) if len(best) == len(INDEX_NAMES) else math.nan
    return {"bench_dirs": [_shown(d) for d in bench_dirs], "policies": rows, "composite": best, "composite_chi": composite}


def budget_markdown(budget: dict) -> str:
    from training.benchmark import TARGET

    runs = ", ".join(f"`{d}`" for d in budget["bench_dirs"])
    lines = ["", f"Where chi goes on the nominal plant ({runs}): "
             "1/chi^2 = sum w_i index_i^2 (5.31) split into the times, the overshoots s1..s6 (weight 0.75, in %) and "
             f"the two eps2 (0.01, in %); chi >= {TARGET['chi']} needs a sum <= {TARGET['chi'] ** -2:.3f}.", "",
             "| policy | chi | sum | times | overshoots | eps2 |", "|---|---|---|---|---|---|"]  # fmt: skip
    for name, p in budget["policies"].items():
        total = p["T"] + p["s"] + p["eps2"]
        shown = f"undefined ({', '.join(p['undefined'])})" if p["undefined"] else f"{p['chi']:.3f}"
        lines.append(f"| {name} | {shown} | {total:.3f} | {p['T']:.3f} | {p['s']:.3f} | {p['eps2']:.3f} |")
    c = budget["composite_chi"]
    if math.isfinite(c):
        lines.append(f"| every index at its best over these policies | {c:.3f} | {c ** -2:.3f} | | | |")
    return "\n".join(lines) + "\n"


def _most_failed(entries: dict, k: int = 4) -> str:
    worst = sorted(((n, e) for e, n in entries.items() if n), reverse=True)[:k]
    return ", ".join(f"{e} {n}" for n, e in worst) or "-"


def _diff(h: dict) -> str:
    if not h["chi_defined"]:
        return "-"
    if h["chi_diff_se"] is None:
        return f"{h['chi_diff_mean']:+.3f} (1 plant, no standard error)"
    return f"{h['chi_diff_mean']:+.3f} ± {h['chi_diff_se']:.3f}"


def markdown(runs: dict) -> str:
    from training.benchmark import TARGET

    plants = sorted({(r["plants"], r["held_out_keys"], r["integrator"]) for r in runs.values()})
    where = "; ".join(f"{n} plants `{keys}`, integrator `{integ}`" for n, keys, integ in plants)
    lines = ["# Training recipes side by side (`python bench/recipe_pilots.py`)", "",
             f"Held-out: the benchmark's randomised plants without sensor noise ({where}); "
             "chi with an undefined chi (a transition never completed) counted 0; ratios to SMC3's on the same "
             "plants. Validation: the recipe's 3 M0 plants (`split(PRNGKey(80000), 3)`).", "",
             "| recipe | seed | selected (stage, env steps) | val. score | chi | chi defined on | chi - SMC3 (defined) "
             "| actuations | air | plants with all 18 | entries failed most (plants) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, run in runs.items():
        smc = run["smc3"]
        lines.append(f"| {name} | SMC3 | - | - | {smc['chi_mean_nan0']:.3f} | {smc['chi_defined']} | - | 1 | 1 "
                     f"| {smc['all_spec_plants']} | {_most_failed(smc['entries_failed'])} |")  # fmt: skip
        for s, seed in run["seeds"].items():
            h, sel = seed["heldout"], seed["selected"]
            lines.append(f"| {name} | {s} | {sel['stage']}, {sel['env_steps']:,} | {sel['score']:.3f} "
                         f"| {h['chi_mean_nan0']:.3f} | {h['chi_defined']} | {_diff(h)} "
                         f"| {h['actuations_ratio']:.2f} | {h['air_ratio']:.2f} | {h['all_spec_plants']} "
                         f"| {_most_failed(h['entries_failed'])} |")  # fmt: skip
    lines += ["", "Per criterion of the target (a seed must meet all of them; 4 of 5 seeds must), the best seed "
              "of each recipe:", "", f"| recipe | plants with all 18 (>= {TARGET['all_spec_fraction']:.1%} of them) "
              f"| chi (>= {TARGET['chi']}) | chi - SMC3 in SEs (>= {TARGET['chi_gain_se']}) "
              f"| actuations (<= {TARGET['actuations_ratio']:.2f}) | air (<= {TARGET['air_ratio']:.2f}) "
              "| seeds meeting the target |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, run in runs.items():
        hs = [seed["heldout"] for seed in run["seeds"].values()]
        z = [h["chi_diff_mean"] / h["chi_diff_se"] for h in hs if h["chi_diff_se"]]
        met = sum(bool(h["target"] and h["target"]["all"]) for h in hs)
        z_best = f"{max(z):+.1f}" if z else "-"
        plants, chi = max(h["all_spec_plants"] for h in hs), max(h["chi_mean_nan0"] for h in hs)
        act, air = min(h["actuations_ratio"] for h in hs), min(h["air_ratio"] for h in hs)
        lines.append(f"| {name} | {plants} | {chi:.3f} | {z_best} | {act:.2f} | {air:.2f} | {met} of {len(hs)} |")
    return "\n".join(lines) + "\n"


def plot(runs: dict, path: Path) -> None:
    import matplotlib

    from training.benchmark import TARGET

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 4.5), gridspec_kw={"width_ratios": [2, 1]})
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, run) in enumerate(runs.items()):
        c = colours[i % len(colours)]
        for j, seed in enumerate(run["seeds"].values()):
            steps = [r["env_steps"] / 1e6 for r in seed["curve"]]
            ax1.plot(steps, [r["val_score"] for r in seed["curve"]], "-", color=c, alpha=0.6, lw=1,
                     label=name if j == 0 else None)  # fmt: skip
            m0 = [r["stage"].startswith("m0") for r in seed["curve"]]  # the M0 stage's validations as triangles
            ax1.plot([x for x, b in zip(steps, m0) if b], [r["val_score"] for r, b in zip(seed["curve"], m0) if b],
                     "^", color=c, ms=3, alpha=0.6)  # fmt: skip
            sel = seed["selected"]
            ax1.plot(sel["env_steps"] / 1e6, sel["score"], "o", color=c, ms=5)
            ax2.plot(i + 0.08 * (j - 2), seed["heldout"]["chi_mean_nan0"], "o", color=c)
        ax2.plot([i - 0.3, i + 0.3], [run["smc3"]["chi_mean_nan0"]] * 2, "k-", lw=1)
    ax2.axhline(TARGET["chi"], color="tab:red", ls="--", lw=1, label=f"target chi {TARGET['chi']}")
    ax1.set(xlabel="env steps [M] (M1 stage, then M0)", ylabel="validation score (mean chi, undefined = 0)",
            title="validation on 3 M0 plants; triangle: M0 stage; dot: the selected policy")  # fmt: skip
    ax1.legend(fontsize=8)
    ax2.set_xticks(range(len(runs)), list(runs), rotation=20, fontsize=8)
    ax2.set(ylabel="chi on 16 held-out plants (undefined = 0)", title="every seed; black: SMC3 in the same run")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", action="append", default=[], metavar="NAME=TRAIN_DIR[:BENCH_DIR]",
                   help="a recipe run (default: the shipped recipe and every benchmarked pilot); BENCH_DIR "
                        "defaults to TRAIN_DIR/benchmark")  # fmt: skip
    p.add_argument("--budget", type=Path, action="append", default=None, metavar="BENCH_DIR",
                   help="a benchmark run whose nominal plant the chi budget is drawn from (repeatable; those absent "
                        "are skipped; default: " + ", ".join(_shown(d) for d in BUDGET_FROM) + ")")  # fmt: skip
    p.add_argument("--out", type=Path, default=PILOTS, help=f"output folder (default {PILOTS})")
    args = p.parse_args(argv)
    runs = {}
    for spec in args.run:
        name, sep, dirs = spec.partition("=")
        if not sep or not name:
            p.error(f"--run {spec!r}: expected NAME=TRAIN_DIR[:BENCH_DIR]")
        train, _, bench = dirs.partition(":")
        runs[name] = (Path(train), Path(bench) if bench else Path(train) / "benchmark")
    runs = runs or default_runs()
    for name, (train, bench) in runs.items():
        for f in (train / "summary.json", bench / "policies.json"):
            if not f.exists():
                p.error(f"--run {name}: {f} does not exist (train with epcjax train --recipe, then benchmark "
                        f"with epcjax benchmark-policies --recipe-run)")  # fmt: skip
    try:
        data = {name: read_run(*dirs) for name, dirs in runs.items()}
    except ValueError as e:
        p.error(str(e))
    args.out.mkdir(parents=True, exist_ok=True)
    out, table = {"runs": data}, markdown(data)
    budget_dirs = [d for d in (args.budget or BUDGET_FROM) if d.joinpath("policies.json").exists()]
    if budget_dirs:
        out["chi_budget"] = chi_budget(budget_dirs)
        table += budget_markdown(out["chi_budget"])
    (args.out / "summary.json").write_text(json.dumps(out, indent=1) + "\n")
    (args.out / "summary.md").write_text(table + "\n![validation curves and held-out chi](curves.png)\n")
    plot(data, args.out / "curves.png")
    print(table)


if __name__ == "__main__":
    main()

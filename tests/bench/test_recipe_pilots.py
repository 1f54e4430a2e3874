"""bench/recipe_pilots.py reads recipe runs and their benchmarks into one table: on two
hand-made runs, every figure of the table is the input's, the target row takes each
criterion's best seed, and a missing run is one argparse error."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import recipe_pilots  # noqa: E402  (bench/recipe_pilots.py)

_FIELDS = ["stage", "chunk", "env_steps", "chunk_s", "eval_return_mean", "eval_return_std", "val_score",
           "val_spec_met", "val_s"]  # fmt: skip


def _paired(chi, defined, diff, se, act, air, all_spec, failed, target_all):
    return {"n": defined, "chi_mean_nan0": chi, "chi_defined": defined, "chi_diff_mean": diff, "chi_diff_se": se,
            "actuations_ratio": act, "air_ratio": air, "all_spec_plants": all_spec, "members": 16,
            "entries_failed": failed, "target": {"all": target_all}}  # fmt: skip


def _make_run(root: Path, seeds: dict, setting: str = "randomized", noise: float = 0.0) -> Path:
    """seeds: seed -> (log rows [(stage, env_steps, val_score)], best (stage, chunk, env_steps, score), paired)."""
    root.mkdir()
    summary, paired = {}, {"SMC3": _paired(1.0, 16, 0.0, 0.0, 1.0, 1.0, 2, {"eps2_engagement": 16}, None)}
    for s, (rows, best, entry) in seeds.items():
        (root / f"seed-{s}").mkdir()
        with (root / f"seed-{s}" / "log.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(_FIELDS)
            for k, (stage, steps, val) in enumerate(rows):
                w.writerow([stage, k, steps, 1.0, -100.0, 1.0, val, 10, 1.0])
        summary[str(s)] = {"best": dict(zip(("stage", "chunk", "env_steps", "score"), best))}
        paired[f"seed {s}"] = entry
    (root / "summary.json").write_text(json.dumps(summary))
    (root / "benchmark").mkdir()
    noisy = {**paired, "SMC3": {**paired["SMC3"], "chi_mean_nan0": -1.0}}  # must never be read
    bench = {"held_out_keys": "split(PRNGKey(90000), 16)", "integrator": "split",
             "settings": {"nominal": {"randomize": 0.0, "noise": 0.0, "members": 1},
                          f"{setting} noisy": {"randomize": 1.0, "noise": 0.25, "members": 16},
                          setting: {"randomize": 1.0, "noise": noise, "members": 16}},
             "paired": {f"{setting} noisy": noisy, setting: paired}}  # fmt: skip
    (root / "benchmark" / "policies.json").write_text(json.dumps(bench))
    return root


def test_table_and_target_row(tmp_path):
    a = _make_run(tmp_path / "a", {
        0: ([("m1", 100, 0.25), ("m1", 200, "nan"), ("m0", 300, 0.5)], ("m0", 2, 300, 0.5),
            _paired(0.75, 12, -0.25, 0.125, 0.5, 2.0, 3, {"T1": 5, "s1": 7, "T2": 0}, False)),
        1: ([("m1", 100, 0.125)], ("m1", 0, 100, 0.125),
            _paired(0.0, 0, None, None, 1.5, 0.875, 0, {"T6": 16}, False)),
        2: ([("m1", 100, 0.0)], ("m1", 0, 100, 0.0),
            _paired(0.5, 8, -0.5, 0.125, 0.75, 1.0, 1, {"T1": 2}, False)),
    })  # fmt: skip
    b = _make_run(tmp_path / "b", {
        0: ([("m1", 100, 1.5)], ("m1", 0, 100, 1.5), _paired(1.5, 1, 0.5, None, 0.625, 1.25, 15, {}, True)),
    }, setting="randomized, noise 0")  # a benchmark run at several noise levels names its settings so  # fmt: skip
    out = tmp_path / "out"
    recipe_pilots.main(["--run", f"first={a}", "--run", f"second={b}:{b / 'benchmark'}", "--out", str(out),
                        "--budget", str(tmp_path / "no-budget")])  # fmt: skip
    data = json.loads((out / "summary.json").read_text())
    assert [r["env_steps"] for r in data["runs"]["first"]["seeds"]["0"]["curve"]] == [100, 300]  # the NaN row dropped
    md = (out / "summary.md").read_text()
    assert "| first | 0 | m0, 300 | 0.500 | 0.750 | 12 | -0.250 ± 0.125 | 0.50 | 2.00 | 3 | s1 7, T1 5 |" in md
    assert "| first | 1 | m1, 100 | 0.125 | 0.000 | 0 | - | 1.50 | 0.88 | 0 | T6 16 |" in md
    assert "| second | 0 | m1, 100 | 1.500 | 1.500 | 1 | +0.500 (1 plant, no standard error) | 0.62 | 1.25 | 15 | - |" \
        in md
    # best of each criterion over the seeds: max plants, max chi, max z, min actuations, min air
    assert "| first | 3 | 0.750 | -2.0 | 0.50 | 0.88 | 0 of 3 |" in md
    assert "| second | 15 | 1.500 | - | 0.62 | 1.25 | 1 of 1 |" in md
    assert (out / "curves.png").stat().st_size > 10_000
    assert "chi_budget" not in data and "Where chi goes" not in md
    assert "-1.000" not in md  # the noisy setting is not the one read
    assert "(16 plants `split(PRNGKey(90000), 16)`, integrator `split`)" in md


def test_missing_run_is_one_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        recipe_pilots.main(["--run", f"x={tmp_path / 'nowhere'}", "--out", str(tmp_path / "out")])
    assert e.value.code == 2
    assert "summary.json does not exist" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit):
        recipe_pilots.main(["--run", "no-equals-sign"])
    noisy = _make_run(tmp_path / "noisy", {0: ([("m1", 100, 0.5)], ("m1", 0, 100, 0.5),
                                              _paired(0.5, 8, -0.5, 0.125, 1.0, 1.0, 0, {}, False))}, noise=0.1)
    with pytest.raises(SystemExit) as e:
        recipe_pilots.main(["--run", f"n={noisy}", "--out", str(tmp_path / "out")])
    assert e.value.code == 2 and "no randomised setting without noise" in capsys.readouterr().err


def test_chi_budget_by_hand(tmp_path):
    from epcjax.control.indices import INDEX_NAMES

    def member(**nonzero):
        return {k: 0.0 for k in INDEX_NAMES} | nonzero

    # weights (5.31): times 1, s_k 0.75, eps2 0.01
    a = member(T1=0.5, s1=1.0, eps2_step=5.0)  # 0.25 + 0.75 + 0.25
    b = member(T1=0.3, s1=2.0, T6=0.1)  # 0.09 + 3.0 + 0.01
    # C: every index 1 but these; T (8 x 1 + 0.04), s (5 x 0.75 + 3.0), eps2 (0.01 + 1.0); T3 undefined
    c = {k: 1.0 for k in INDEX_NAMES} | {"T0-95%": 0.2, "s6": 2.0, "eps2_engagement": 10.0, "T3": None}
    pols = {name: {"nominal": {"members": [m]}} for name, m in (("A", a), ("B", b), ("C", c))}
    (tmp_path / "policies.json").write_text(json.dumps({"policies": pols}))
    budget = recipe_pilots.chi_budget([tmp_path])
    parts = {n: ({g: p[g] for g in ("T", "s", "eps2")}, p["undefined"]) for n, p in budget["policies"].items()}
    assert parts["A"][0] == pytest.approx({"T": 0.25, "s": 0.75, "eps2": 0.25}) and parts["A"][1] == []
    assert parts["B"][0] == pytest.approx({"T": 0.10, "s": 3.0, "eps2": 0.0}) and parts["B"][1] == []
    assert parts["C"][0] == pytest.approx({"T": 8.04, "s": 6.75, "eps2": 1.01}) and parts["C"][1] == ["T3"]
    assert budget["composite_chi"] == pytest.approx((0.09 + 0.75 + 0.0) ** -0.5)  # T1 0.3, s1 1.0, eps2 0, T6 0, T3 0
    md = recipe_pilots.budget_markdown(budget)
    assert "| A | 0.894 | 1.250 | 0.250 | 0.750 | 0.250 |" in md
    assert f"| {1 / 0.84 ** 0.5:.3f} | 0.840 |" in md
    assert "| C | undefined (T3) | 15.800 | 8.040 | 6.750 | 1.010 |" in md


def test_chi_budget_over_two_runs_names_each_policy_by_its_run(tmp_path):
    """The composite takes every index at its best over the policies of both runs, and the same
    policy name in two runs gives two rows, each named after its run's folder."""
    from epcjax.control.indices import INDEX_NAMES

    base = {k: 1.0 for k in INDEX_NAMES}
    runs = []
    for run, smc3 in (("first", base | {"T1": 0.5}), ("second", base | {"s1": 0.0})):
        (tmp_path / run / "benchmark").mkdir(parents=True)
        pols = {"SMC3": {"nominal": {"members": [smc3]}}}
        (tmp_path / run / "benchmark" / "policies.json").write_text(json.dumps({"policies": pols}))
        runs.append(tmp_path / run / "benchmark")
    budget = recipe_pilots.chi_budget(runs)
    assert sorted(budget["policies"]) == ["SMC3 (first)", "SMC3 (second)"]
    assert budget["policies"]["SMC3 (first)"]["T"] == pytest.approx(9.25)  # 9 x 1 + 0.5^2
    # T1 0.5 from the first run, s1 0 from the second, every other index 1
    assert budget["composite_chi"] == pytest.approx((9.25 + 5 * 0.75 + 2 * 0.01) ** -0.5)
    out = tmp_path / "out"
    a = _make_run(tmp_path / "a", {0: ([("m1", 100, 0.5)], ("m1", 0, 100, 0.5),
                                       _paired(0.5, 8, -0.5, 0.125, 1.0, 1.0, 0, {}, False))})  # fmt: skip
    recipe_pilots.main(["--run", f"a={a}", "--out", str(out), "--budget", str(runs[0]), "--budget", str(runs[1]),
                        "--budget", str(tmp_path / "absent")])  # fmt: skip
    md = (out / "summary.md").read_text()
    assert "| SMC3 (second) |" in md and "first/benchmark`" in md and "absent" not in md

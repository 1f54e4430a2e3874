"""Bad checkpoints and bad observations are refused with the value named; the benchmark's paired
statistics and target check against hand-computed values."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import numpy as np
import pytest

import epcjax  # noqa: F401  (float64)

ROOT = Path(__file__).resolve().parents[2]
STORED = ROOT / "bench/results/rl/ppo-m1/best"  # a stored PPO checkpoint of the 'flow' M1 env


def _policy(obs_dim=12):
    from training.policy import MLPPolicy

    return MLPPolicy.init(jax.random.PRNGKey(0), obs_dim, 1, hidden=(4,), squash="clip")


def test_a_nan_observation_raises_even_under_jit_and_a_wrong_size_names_the_size():
    pol = _policy()
    ok = np.zeros(12)
    assert np.isfinite(np.asarray(jax.jit(lambda o: pol(o))(ok))).all()
    bad = ok.copy()
    bad[3] = np.nan
    with pytest.raises(Exception, match=r"observation entry is NaN or inf"):
        jax.block_until_ready(jax.jit(lambda o: pol(o))(bad))
    with pytest.raises(Exception, match=r"observation entry is NaN or inf"):
        jax.block_until_ready(jax.vmap(pol)(np.stack([ok, bad])))
    with pytest.raises(ValueError, match=r"observations of size 12 \(last axis\), got shape \(13,\)"):
        pol(np.zeros(13))


def test_damaged_checkpoints_are_refused_naming_the_file(tmp_path):
    from training.policy import load, save

    d = save(_policy(), tmp_path / "ck", {"algo": "test"})
    (d / "policy.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ValueError, match=r"damaged checkpoint at '.*ck'"):
        load(d)
    d2 = save(_policy(), tmp_path / "ck2", {"algo": "test"})
    (d2 / "policy.json").write_text("{")
    with pytest.raises(ValueError, match=r"damaged checkpoint at '.*ck2'.*JSONDecodeError"):
        load(d2)
    d3 = save(_policy(), tmp_path / "ck3", {"algo": "test"})
    meta = json.loads((d3 / "policy.json").read_text())
    meta["policy"]["n_layers"] = 3
    (d3 / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"damaged checkpoint at '.*ck3'.*KeyError"):
        load(d3)


def test_the_benchmark_refuses_a_checkpoint_of_another_env_or_action_before_running(tmp_path, capsys):
    from epcjax.cli import main
    from training.policy import load, save

    pol, meta = load(STORED)
    assert meta["env_kwargs"]["action"] == "flow"
    small = save(_policy(obs_dim=int(pol.obs_mean.shape[0]) - 1), tmp_path / "small", meta)
    with pytest.raises(SystemExit):
        main(["benchmark-policies", "--no-smc", "--extra", f"X={small}", "--out", str(tmp_path / "o1")])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "takes observations of size" in err[0] and "'X'" in err[0], err
    duty = save(pol, tmp_path / "duty", {**meta, "env_kwargs": {**meta["env_kwargs"], "action": "duty"}})
    with pytest.raises(SystemExit):
        main(["benchmark-policies", "--no-smc", "--extra", f"Y={duty}", "--out", str(tmp_path / "o2")])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trained with the 'duty' action coding" in err[0], err
    (duty / "policy.npz").write_bytes(b"")
    with pytest.raises(SystemExit):
        main(["benchmark-policies", "--no-smc", "--extra", f"Y={duty}", "--out", str(tmp_path / "o3")])
    assert "damaged checkpoint" in capsys.readouterr().err
    assert not any((tmp_path / o).exists() for o in ("o1", "o2", "o3"))  # nothing written


def test_a_checkpoint_is_checked_against_the_observation_it_was_trained_with(tmp_path):
    """A policy trained without the reference preview (n_preview = 1) has 4 observation entries
    fewer than the default env: the benchmark rebuilds the env with its keywords and accepts it,
    and refuses the same weights under the default keywords."""
    from training.benchmark import core_for, load_policies, m0_env
    from training.policy import load, save

    core, params = m0_env(integrator="split")
    pol, meta = load(STORED)
    n = int(pol.obs_mean.shape[0])
    short = save(_policy(obs_dim=n - 4), tmp_path / "short", {**meta, "env_kwargs": {**meta["env_kwargs"], "n_preview": 1}})
    assert core_for(core, load(short)[1]).obs_dim == n - 4 == core.obs_dim - 4
    assert set(load_policies({"short": short}, core, params)) == {"short"}
    plain = save(_policy(obs_dim=n - 4), tmp_path / "plain", meta)
    with pytest.raises(ValueError, match=rf"observations of size {n - 4}, the env gives {n}"):
        load_policies({"plain": plain}, core, params)


def _member(chi, act, air, fail=()):
    from epcjax.control import indices as I

    m = {n: (2 * I.SPEC[n] if n in fail else 0.5 * I.SPEC[n]) for n in I.INDEX_NAMES}
    m.update(chi=chi, actuations=act, air_kg=air)
    return m


def test_paired_differences_and_the_target_check_against_hand_computed_values():
    from training.benchmark import paired

    base = [_member(1.0, 1000, 0.010), _member(1.1, 1200, 0.012), _member(0.9, 800, 0.008), _member(1.0, 1000, 0.010)]
    good = [_member(1.5, 600, 0.010), _member(1.6, 700, 0.011), _member(1.35, 500, 0.008), _member(1.45, 650, 0.010)]
    bad = [_member(None, 2000, 0.05, fail=("T1",)), _member(1.2, 900, 0.011), _member(1.0, 700, 0.009),
           _member(1.3, 1000, 0.010, fail=("s1", "T1"))]  # fmt: skip
    res = {"settings": {"nominal": {"members": 1}, "plants": {"members": 4}},
           "policies": {"SMC3": {"plants": {"members": base}}, "good": {"plants": {"members": good}},
                        "bad": {"plants": {"members": bad}},
                        "SMC4": {"meta": {"algo": "smc"}, "plants": {"members": good}}}}  # fmt: skip
    out = paired(res)
    # the target is for learned policies: none for an SMC baseline, whose paired figures stay
    assert out["plants"]["SMC4"]["target"] is None
    assert out["plants"]["SMC4"]["chi_diff_mean"] == pytest.approx(out["plants"]["good"]["chi_diff_mean"])
    assert list(out) == ["plants"]  # a single-member setting has no paired statistics
    g, b = out["plants"]["good"], out["plants"]["bad"]
    d = np.array([0.5, 0.5, 0.45, 0.45])
    assert g["chi_diff_mean"] == pytest.approx(d.mean())
    assert g["chi_diff_se"] == pytest.approx(np.std(d, ddof=1) / 2.0)
    assert g["actuations_ratio"] == pytest.approx(np.mean([0.6, 700 / 1200, 500 / 800, 0.65]))
    assert g["air_ratio"] == pytest.approx(np.mean([1.0, 11 / 12, 1.0, 1.0]))
    assert g["all_spec_plants"] == 4 and g["chi_mean_nan0"] == pytest.approx(1.475)
    assert g["target"] == {"all_spec": True, "chi": True, "chi_gain": True, "actuations": True, "air": True, "all": True}
    # undefined chi: left out of the difference (n = 3), counted 0 in the mean; T1 failed on 2 plants
    assert b["n"] == 3 and b["chi_defined"] == 3
    assert b["chi_diff_mean"] == pytest.approx(np.mean([0.1, 0.1, 0.3]))
    assert b["chi_mean_nan0"] == pytest.approx((0 + 1.2 + 1.0 + 1.3) / 4)
    assert b["entries_failed"]["T1"] == 2 and b["entries_failed"]["s1"] == 1 and b["all_spec_plants"] == 2
    assert not b["target"]["all"] and not b["target"]["chi_gain"] and not b["target"]["all_spec"]
    assert math.isnan(out["plants"]["SMC3"]["chi_diff_se"]) is False and out["plants"]["SMC3"]["chi_diff_mean"] == 0.0


def test_paired_table_shows_no_standard_error_where_none_exists():
    """A chi difference over no plant shows as "-", over one plant without a standard error (not
    as nan), over several as mean ± standard error."""
    from training.benchmark import paired, paired_markdown

    base = [_member(1.0, 1000, 0.010), _member(1.1, 1000, 0.010), _member(0.9, 1000, 0.010)]
    res = {"settings": {"plants": {"members": 3}},
           "policies": {"SMC3": {"plants": {"members": base}},
                        "none": {"plants": {"members": [_member(None, 900, 0.01)] * 3}},
                        "one": {"plants": {"members": [_member(0.5, 900, 0.01)] + [_member(None, 900, 0.01)] * 2}},
                        "all": {"plants": {"members": [_member(1.2, 900, 0.01), _member(1.2, 900, 0.01),
                                                       _member(1.0, 900, 0.01)]}}}}  # fmt: skip
    rows = {line.split(" | ")[0].lstrip("| "): line.split(" | ")[3] for line in paired_markdown(paired(res)).splitlines()
            if line.startswith("| ") and " of 3 " in line}  # fmt: skip
    assert rows["none"] == "- (0)"
    assert rows["one"] == "-0.500 (1, no standard error)"
    assert rows["all"] == f"+0.133 ± {np.std([0.2, 0.1, 0.1], ddof=1) / np.sqrt(3):.3f} (3)"
    assert "nan" not in "".join(rows.values())

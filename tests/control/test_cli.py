"""``epcjax benchmark-control --quick`` end to end on one M2 controller (in-process)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from epcjax.cli import main
from epcjax.control import indices as I
from epcjax.control.base import X100


def test_benchmark_control_quick_writes_table_and_npz(tmp_path, capsys):
    out = tmp_path / "control"
    assert main(["benchmark-control", "--controllers", "SMC", "--quick", "--out", str(out), "--no-progress"]) == 0
    js = json.loads((out / "table5_1.json").read_text())
    c = js["controllers"]["SMC"]
    for k in ("T0-95%", "T100-95%", "T0-5%", "T100-5%", "eps2_step", "T1", "s1", "eps2_engagement", "chi",
              "spec_pass", "actuations", "air_kg"):  # fmt: skip
        assert k in c
    assert c["spec_pass"]["T0-95%"] and c["spec_pass"]["T1"] and c["spec_pass"]["s1"]
    assert c["T2"] is None  # the quick engagement test ends after the first jump
    assert c["air_kg"] > 0
    assert set(c["spec_pass"]) == set(I.INDEX_NAMES)  # the 18 entries; the extra eps2 forms are reported only
    for test in ("step", "engagement"):
        d = np.load(out / f"SMC-{test}.npz")
        for k in ("t", "x_ref", "x_pst", "p_ch", "sigma_v", "md_sl", "md_be"):
            assert d[k].shape == d["t"].shape
        assert np.all(np.diff(d["t"]) > 0)
        # eps2 (5.30) is the mean absolute error in % of X100 of the saved run; printed = RMS^2 / 100
        e, T = np.abs(d["x_ref"] - d["x_pst"]), d["t"][-1] - d["t"][0]
        mae = 100 * float(np.sum(0.5 * np.diff(d["t"]) * (e[1:] + e[:-1]))) / T / X100
        assert c[f"eps2_{test}"] == pytest.approx(mae, rel=1e-9)
        assert c[f"eps2_printed_{test}"] == pytest.approx(c[f"eps2_rms_{test}"] ** 2 / 100, rel=1e-9)
    md = (out / "table5_1.md").read_text()
    assert "T0-95%" in md and "SMC thesis" in md and "eps2 printed form" in md and "eps2 RMS" in md
    assert (out / "fig5.14-m2-step.png").stat().st_size > 10_000
    assert "chi" in capsys.readouterr().out


def test_unknown_controller_is_named(tmp_path):
    with pytest.raises(SystemExit, match="SMC9"):
        main(["benchmark-control", "--controllers", "SMC9", "--out", str(tmp_path)])

"""The command line: every promised file is written, with the promised columns."""

import json

import numpy as np

from epcjax.cli import build_parser, main
from epcjax.models.m0 import STATE_NAMES
from tests.conftest import N_SAVE

# A short horizon for the single-model run (the files, not the physics, are under test here);
# both runs save N_SAVE samples, the output-grid length of the session's scenario runs
# (tests/conftest.py), so they reuse those compilations instead of compiling their own.
T1, DT = "0.08", repr(0.08 / (N_SAVE - 1))
DT_DEFAULT = repr(1.4 / (N_SAVE - 1))  # the default job: the whole clutching scenario (1.4 s)


def test_help_explains_every_command():
    text = build_parser().format_help()
    assert "simulate" in text and "Run a scenario" in text


def test_default_job_writes_everything(tmp_path):
    assert main(["simulate", "--dt-save", DT_DEFAULT, "--out", str(tmp_path), "--no-progress"]) == 0
    for name in ("m0", "m1", "m2"):
        for ext in ("npz", "csv"):
            assert (tmp_path / f"clutching-{name}.{ext}").is_file()
    assert (tmp_path / "clutching-comparison.png").stat().st_size > 10_000
    dev = json.loads((tmp_path / "clutching-deviation.json").read_text())
    for name in ("m1", "m2"):
        assert set(dev[name]) == {"p_ch", "x_pst", "total"} and all(np.isfinite(list(dev[name].values())))
    z = np.load(tmp_path / "clutching-m0.npz")
    expect = ["t", *STATE_NAMES, "u_term_sl", "u_term_bl", "u_term_se", "u_term_be", "T_ch"]
    assert list(z["columns"]) == expect
    assert z["t"][-1] == 1.4 and len(z["t"]) == N_SAVE
    header = (tmp_path / "clutching-m0.csv").read_text().splitlines()[0]
    assert header.split(",") == expect
    z1 = np.load(tmp_path / "clutching-m1.npz")
    assert list(z1["columns"])[:4] == ["t", "p_ch", "v_pst", "x_pst"]


def test_single_model_run_writes_valve_and_chamber_plots(tmp_path):
    args = ["simulate", "--model", "m0", "--scenario", "engage-both", "--t1", T1, "--dt-save", DT,
            "--out", str(tmp_path), "--no-progress", "--smoothing", "2.0"]  # fmt: skip
    assert main(args) == 0
    for f in ("engage-both-m0.npz", "engage-both-m0.csv", "engage-both-m0-valves.png", "engage-both-m0-chamber.png"):
        assert (tmp_path / f).is_file(), f
    z = np.load(tmp_path / "engage-both-m0.npz")
    assert z["p_ch"][0] == 4e5 and np.all(np.isfinite(z["p_ch"]))

"""Bad command-line input ends in one ``epcjax <command>: error: ...`` line and exit status 2.

Every case checks the exit status, that stderr is exactly one line naming the command and the
bad value, and that no output file or folder is left behind. The cases fail before any solve.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from epcjax.cli import main

CHECKPOINT = Path(__file__).parents[2] / "bench/results/rl/apg-m2-residual-gain/best"


def _run_bad(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    captured = capsys.readouterr()
    assert exc.value.code == 2
    return captured.err


def _cases(tmp: Path):
    """(argv, command, words the message must contain)."""
    (tmp / "a-file").write_text("x")
    out = str(tmp / "out")
    return [
        (["simulate", "--rtol", "-1", "--out", out], "simulate", ["--rtol", "-1", "(0, 1)"]),
        (["simulate", "--rtol", "2", "--out", out], "simulate", ["--rtol", "2"]),
        (["simulate", "--atol", "0", "--out", out], "simulate", ["--atol", "> 0"]),
        (["simulate", "--dt-save", "nan", "--out", out], "simulate", ["--dt-save", "nan"]),
        (["simulate", "--smoothing", "soft", "--out", out], "simulate", ["--smoothing", "soft", "hard"]),
        (["simulate", "--smoothing", "-0.5", "--out", out], "simulate", ["--smoothing", "-0.5"]),
        (["simulate", "--solver", "euler9", "--out", out], "simulate", ["--solver", "euler9", "rodas5p"]),
        (["simulate", "--model", "m9", "--out", out], "simulate", ["--model", "m9", "m0"]),
        (["simulate", "--scenario", "nope", "--out", out], "simulate", ["--scenario", "nope", "clutching"]),
        (["simulate", "--model", "m0", "--scenario", "m2-engage-max", "--out", out], "simulate", ["m2-engage-max", "m0"]),
        (["simulate", "--out", str(tmp / "a-file")], "simulate", ["--out", "a-file", "not a directory"]),
        (["simulate", "--out", str(tmp / "a-file" / "sub")], "simulate", ["--out", "a-file", "not a directory"]),
        (["sensitivity", "--params", "A_pst,bogus", "--out", out], "sensitivity", ["--params", "bogus", "A_pst"]),
        (["sensitivity", "--n-save", "1", "--out", out], "sensitivity", ["--n-save", ">= 2", "1"]),
        (["sensitivity", "--model", "m0", "--scenario", "m2-disengage-max", "--out", out], "sensitivity",
         ["m2-disengage-max"]),
        (["sweep", "--grid", "V_d=abc", "--out", out], "sweep", ["--grid", "V_d", "abc"]),
        (["sweep", "--grid", "V_d=-1e-3:1e-3:3", "--out", out], "sweep", ["--grid", "V_d", "-0.001", "> 0"]),
        (["sweep", "--grid", "bogus=1,2", "--out", out], "sweep", ["--grid", "bogus"]),
        (["sweep", "--grid", "V_d=1e-3,2e-3", "--plot-state", "q", "--out", out], "sweep", ["--plot-state", "q"]),
        (["sweep", "--members", str(tmp / "missing.json"), "--out", out], "sweep", ["--members", "missing.json"]),
        (["sweep", "--out", out], "sweep", ["--grid", "--members"]),
        (["stability", "--vd-min", "0", "--out", out], "stability", ["--vd-min", "0"]),
        (["identify", "--max-iter", "0", "--out", out], "identify", ["--max-iter", "0"]),
        (["benchmark-control", "--controllers", "SMC9", "--out", out], "benchmark-control", ["SMC9", "LQ"]),
        (["evaluate", str(tmp / "no-checkpoint"), "--out", out], "evaluate", ["no-checkpoint"]),
        (["evaluate", str(tmp), "--out", out], "evaluate", ["checkpoint", "policy.json"]),
        (["evaluate", str(CHECKPOINT), "--randomize", "2", "--out", out], "evaluate", ["--randomize", "[0, 1]", "2"]),
        (["benchmark-policies", "--apg", str(tmp / "no-checkpoint"), "--out", out], "benchmark-policies",
         ["--apg", "no-checkpoint"]),
        (["benchmark-policies", "--pulse", "SMC3", "--out", out], "benchmark-policies", ["NAME=FRACTION", "SMC3"]),
        (["benchmark-policies", "--pulse", "PPO=0.1", "--out", out], "benchmark-policies", ["PPO", "SMC3"]),
        (["benchmark-policies", "--pulse", "SMC3=1.5", "--out", out], "benchmark-policies", ["1.5", "(0, 1]"]),
        (["train", "--env", "epcjax/ClutchM7-v0", "--out", out], "train", ["--env", "ClutchM7"]),
        (["train", "--algo", "apg", "--env", "epcjax/ClutchM0-v0", "--out", out], "train", ["apg", "M0"]),
        (["train", "--steps", "0", "--out", out], "train", ["--steps", "0"]),
    ]


def test_every_bad_input_is_one_line_with_exit_status_2(tmp_path, capsys):
    for argv, command, words in _cases(tmp_path):
        err = _run_bad(argv, capsys)
        lines = err.strip().splitlines()
        assert len(lines) == 1, (argv, err)
        assert lines[0].startswith(f"epcjax {command}: error: "), (argv, err)
        for w in words:
            assert w in lines[0], (argv, w, err)
        assert not (tmp_path / "out").exists(), argv
        assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"], argv  # no staging folder either


def test_an_unknown_command_is_one_line(capsys):
    err = _run_bad(["bogus"], capsys)
    assert err.strip().splitlines() == [err.strip()] and err.startswith("epcjax: error:") and "bogus" in err


def test_the_command_line_exits_with_2_and_no_traceback(tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, EPCJAX_COMPILE_CACHE="0")
    env.pop("EPCJAX_DEBUG", None)
    for argv, named in ((["simulate", "--rtol", "-1"], "-1"), (["sweep", "--grid", "V_d=-1e-3:1e-3:3"], "V_d=-0.001")):
        p = subprocess.run([sys.executable, "-m", "epcjax.cli", *argv, "--out", str(out)], capture_output=True,
                           text=True, env=env, cwd=tmp_path, timeout=300)  # fmt: skip
        assert p.returncode == 2, p.stderr
        assert "Traceback" not in p.stderr
        assert len(p.stderr.strip().splitlines()) == 1 and p.stderr.startswith(f"epcjax {argv[0]}: error:")
        assert named in p.stderr
        assert p.stdout == ""
        assert list(tmp_path.iterdir()) == []


def test_debug_shows_the_traceback_of_an_input_error(tmp_path, capsys, monkeypatch):
    argv = ["sweep", "--grid", "V_d=-1e-3:1e-3:3", "--out", str(tmp_path / "out")]
    err = _run_bad([*argv, "--debug"], capsys)
    assert "Traceback" in err and "V_d must be > 0" in err
    assert err.strip().splitlines()[-1].startswith("epcjax sweep: error:")
    monkeypatch.setenv("EPCJAX_DEBUG", "1")
    assert "Traceback" in _run_bad(argv, capsys)
    assert not (tmp_path / "out").exists()


def test_a_failure_during_the_run_keeps_its_traceback_and_leaves_no_output(tmp_path, monkeypatch):
    import epcjax.cli.simulate as sim

    def broken(*args, **kwargs):
        (args[-1] / "half-written.csv").write_text("t,p_ch\n0,")
        raise RuntimeError("solver blew up")

    monkeypatch.setattr(sim, "_run", broken)
    with pytest.raises(RuntimeError, match="solver blew up"):
        main(["simulate", "--out", str(tmp_path / "a" / "b"), "--no-progress", "--no-compile-cache"])
    assert list(tmp_path.iterdir()) == []


def test_a_missing_rl_extra_names_the_install_command(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rejax", None)  # importlib.util.find_spec("rejax") is None now
    err = _run_bad(["train", "--steps", "10", "--out", str(tmp_path / "out")], capsys)
    assert err.strip().splitlines() == [err.strip()]
    assert err.startswith("epcjax train: error:") and "rejax" in err
    assert 'install the rl extra: pip install -e ".[rl]"' in err
    assert not (tmp_path / "out").exists()

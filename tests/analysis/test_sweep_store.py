"""Sweep plans, stores and bad input, without solving: chunk blocks tile the layout, the settings
name what differs, units label every parameter and state, and bad input (grid values, output
paths, scheduler addresses, a missing Dask) fails before anything is written, in the API and as
one line on the command line."""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import epcjax
from epcjax.analysis import _sweep_plan as plan
from epcjax.analysis import _sweep_store as store
from epcjax.analysis import sweep as sw

SCENARIO = "m2-disengage-max"


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 9), min_size=1, max_size=3), st.integers(1, 40), st.data())
def test_chunks_tile_the_layout_in_blocks(shape, budget, data):
    """Every member is in exactly one chunk, no chunk exceeds the budget, every chunk is one block
    of the stored chunk grid; with sort_by the sorted axis runs outermost, in ascending value."""
    names = ("V_d", "k_pst", "p_amb")[: len(shape)]
    grid = {n: np.linspace(1.0, 2.0, k) * (1 + j) for j, (n, k) in enumerate(zip(names, shape))}
    sort_by = data.draw(st.sampled_from([None, *names]))
    if sort_by is not None:
        grid[sort_by] = grid[sort_by][::-1].copy()  # descending: blocks must come in ascending order
    layout = plan.make_layout(grid, None, sort_by)
    first = None if sort_by is None else names.index(sort_by)
    block = plan.block_shape(layout.shape, budget, first)
    regions = plan.chunk_regions(layout, block, sort_by)
    assert math.prod(block) <= budget
    seen = np.concatenate([layout.members_at(r) for r in regions])
    assert sorted(seen.tolist()) == list(range(math.prod(shape)))
    for r in regions:
        for s, b, n in zip(r, block, layout.shape):
            assert s.start % b == 0 and s.stop == min(s.start + b, n)  # aligned with the stored chunks
    if sort_by is not None:
        means = [float(np.mean(grid[sort_by][r[first]])) for r in regions]
        assert means == sorted(means)


def test_member_lists_are_laid_out_sorted_and_read_back_in_order():
    members = [{"V_d": v} for v in (3e-4, 1e-4, 2e-4, 5e-4)]
    layout = plan.make_layout(None, members, "V_d")
    assert layout.position.tolist() == [1, 2, 0, 3] and layout.coords["member"].tolist() == [1, 2, 0, 3]
    block = plan.block_shape(layout.shape, 2)
    assert [layout.members_at(r).tolist() for r in plan.chunk_regions(layout, block, "V_d")] == [[1, 2], [0, 3]]


def test_settings_name_what_differs(m2):
    layout = plan.make_layout({"V_d": [1e-3, 2e-3]}, None)
    base = dict(scenario=SCENARIO, layout=layout, t0=0.0, t1=0.05, n_save=11, config=epcjax.SolverConfig(),
                block=(2,), sort_by=None)  # fmt: skip
    a = plan.make_settings(m2, **base)
    assert a.key == plan.make_settings(m2, **base).key and a.differences(a) == []
    other = epcjax.M2(params=epcjax.params.replace(m2.params, m_pst=10.0), smoothing=m2.smoothing)
    b = plan.make_settings(other, **{**base, "t1": 0.1, "config": epcjax.SolverConfig(max_steps=5),
                                     "layout": plan.make_layout({"V_d": [1e-3, 3e-3]}, None)})  # fmt: skip
    assert a.key != b.key
    assert a.differences(b) == ["parameters.m_pst: 9.3922 in the store, 10 here",
                                "solver.max_steps: 100000 in the store, 5 here", "the values of V_d differ",
                                "t1: 0.05 in the store, 0.1 here"]  # fmt: skip
    smooth = epcjax.M2(params=m2.params, smoothing=m2.smoothing.scaled(2.0))
    assert plan.make_settings(smooth, **base).differences(a) == [
        "the model differs (its load characteristic, smoothing or structure)"]


def test_units_label_every_parameter_and_state():
    assert set(epcjax.params.names()) <= set(epcjax.params.UNITS)
    for name in ("m0", "m1", "m2"):
        for s in epcjax.make_model(name).state_names:
            units, long_name = store.state_label(s)
            assert units in ("A", "m/s", "m", "kg", "Pa") and long_name != s, s


ONE = {"grid": {"V_d": [1e-3]}}
DASK = {**ONE, "client": "tcp://127.0.0.1:1"}


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"grid": {"V_d": [1e-3, float("nan")]}}, ValueError,
         r"grid axis 'V_d': values must be finite numbers, got nan at index 1"),
        ({"grid": {"V_d": [float("inf")]}}, ValueError, r"got inf at index 0"),
        ({"grid": {"V_d": ["big"]}}, ValueError, r"grid axis 'V_d': values must be numbers, got \['big'\]"),
        ({"members": [{"V_d": 1e-3}, {"V_d": float("-inf")}]}, ValueError, r"members: parameter 'V_d'.*-inf at index 1"),
        ({"grid": {"alpha": [0.5, 1.5]}}, ValueError, r"member 1 \(alpha=1\.5\).*must lie in \(0\.0, 1\.0\], got 1\.5"),
        ({"grid": {"V_d": [-1e-3]}}, ValueError, r"member 0 \(V_d=-0\.001\).*V_d must be > 0"),
        ({"grid": {"Vd": [1e-3]}}, KeyError, r"unknown parameter 'Vd'; allowed: .*V_d"),
        ({**ONE, "sort_by": "k_pst"}, ValueError, r"sort_by must be one of the swept names \('V_d',\), got 'k_pst'"),
        ({**ONE, "format": "hdf5"}, ValueError, r"format must be one of zarr, npz, got 'hdf5'"),
        ({**DASK, "out": None}, ValueError, r"a sweep on Dask needs out=PATH"),
        ({**DASK, "devices": []}, ValueError, r"devices= is for a sweep in this process"),
        ({**ONE, "client": "nonsense::address"}, ValueError, r"scheduler address 'nonsense::address' is not valid"),
        ({**DASK, "connect_timeout": 0}, ValueError, r"connect_timeout must be a finite number > 0 \[s\], got 0"),
    ],
)
def test_bad_input_is_named_before_anything_is_written(m2, tmp_path, kwargs, error, match):
    kwargs = {"out": tmp_path / "s.zarr", **kwargs}
    with pytest.raises(error, match=match):
        sw.sweep(m2, SCENARIO, progress=False, **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_bad_output_paths_are_refused(m2, tmp_path):
    (tmp_path / "a-file").write_text("x")
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "keep.txt").write_text("x")
    cases = [(tmp_path / "a-file", "zarr", r"'.*a-file' exists and is not a directory"),
             (tmp_path / "a-file" / "s.zarr", "zarr", r"cannot create '.*s.zarr': '.*a-file' is not a directory"),
             (tmp_path / "notes", "zarr", r"'.*notes' is a non-empty directory that is not a sweep store"),
             (tmp_path / "a-file", "npz", r"'.*a-file' exists and is not a directory")]  # fmt: skip
    for out, fmt, match in cases:
        with pytest.raises(ValueError, match=match):
            sw.sweep(m2, SCENARIO, grid={"V_d": [1e-3]}, out=out, format=fmt, progress=False)
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a-file", "keep.txt", "notes"]
    with pytest.raises(FileNotFoundError, match="no sweep at"):
        sw.load(tmp_path / "notes")


def test_an_unreachable_scheduler_fails_fast(m2, tmp_path):
    start = time.perf_counter()
    with pytest.raises(ConnectionError, match=r"cannot reach the Dask scheduler at 'tcp://127.0.0.1:1' within 1 s"):
        sw.sweep(m2, SCENARIO, grid={"V_d": [1e-3]}, out=tmp_path / "s.zarr", client="tcp://127.0.0.1:1",
                 connect_timeout=1, progress=False)  # fmt: skip
    assert time.perf_counter() - start < 20
    assert list(tmp_path.iterdir()) == []


def test_a_missing_dask_names_the_extra(m2, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(ImportError, match=r"pip install 'epcjax\[cluster\]'"):
        sw.sweep(m2, SCENARIO, grid={"V_d": [1e-3]}, out=tmp_path / "s.zarr", client="tcp://127.0.0.1:1",
                 progress=False)  # fmt: skip
    with pytest.raises(ImportError, match=r"pip install 'epcjax\[cluster\]'"):
        sw.local_cluster(2)
    assert list(tmp_path.iterdir()) == []


def test_cli_bad_sweep_input_is_one_line(tmp_path, capsys):
    from epcjax.cli import main

    (tmp_path / "a-file").write_text("x")
    out = str(tmp_path / "out")
    cases = [
        (["--scheduler", "tcp://127.0.0.1:1", "--connect-timeout", "1"], ["--scheduler", "tcp://127.0.0.1:1", "1 s"]),
        (["--scheduler", "nonsense::address"], ["--scheduler", "nonsense::address"]),
        (["--local-workers", "0"], ["--local-workers", ">= 1", "0"]),
        (["--local-workers", "2", "--scheduler", "tcp://127.0.0.1:1"], ["--scheduler", "--local-workers"]),
        (["--connect-timeout", "-1", "--scheduler", "tcp://127.0.0.1:1"], ["--connect-timeout", "-1"]),
        (["--format", "hdf5"], ["--format", "hdf5", "zarr"]),
        (["--grid", "alpha=0.5,1.5"], ["--grid", "alpha=1.5", "(0.0, 1.0]"]),
        (["--grid", "V_d=1e-3,inf"], ["--grid", "V_d", "inf"]),
    ]
    for extra, words in cases:
        argv = ["sweep", *(["--grid", "V_d=1e-3"] if "--grid" not in extra else []), *extra, "--out", out]
        with pytest.raises(SystemExit) as exc:
            main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert exc.value.code == 2 and len(err) == 1 and err[0].startswith("epcjax sweep: error: "), (argv, err)
        for w in words:
            assert w in err[0], (argv, w, err)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"], argv
    with pytest.raises(SystemExit):
        main(["sweep", "--grid", "V_d=1e-3", "--out", str(tmp_path / "a-file")])
    assert "--out" in capsys.readouterr().err

"""Sweeps: sharded == unsharded on 2 forced CPU devices, failures recorded, resume (NPZ files and
the Zarr store), labels."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import epcjax
from epcjax.analysis import sweep as sw


def test_sweep_sharded_equals_unsharded(worker):
    res = worker("sharding")
    z = np.load(f"{res['_dir']}/result.npz")
    assert res["n_devices"] == 2 and res["platform"] == "cpu"
    assert res["meta_sharded"]["output_devices"] == 2  # the batch really was split
    assert res["meta_single"]["output_devices"] == 1
    np.testing.assert_array_equal(z["codes_sharded"], z["codes_single"])
    # To rounding, not bit for bit: each device runs the chunk's members 2 at a time, the single
    # device 4 at a time, and XLA vectorises the two programs differently (at XLA's default
    # optimisation level the two differ by ~4e-13 relative; a wrong member would differ by the
    # solver tolerance or more)
    np.testing.assert_allclose(z["y_sharded"], z["y_single"], rtol=1e-10, atol=0.0)


def test_sweep_sharded_in_process_imports_no_dask(worker):
    """The sweeps of the sharding job (Zarr and NPZ, in process) never import Dask: it is the
    optional extra of the Dask execution only."""
    assert worker("sharding")["dask_imported"] == []


def test_sweep_sharded_records_failures_and_resumes(worker):
    res = worker("sharding")
    z = np.load(f"{res['_dir']}/result.npz")
    # Member 1 (k_pst = 1e6) is too stiff for Tsit5 within 300 steps; the others succeed.
    assert list(np.nonzero(z["codes_sharded"])[0]) == [1]
    (f,) = res["failed"]
    assert f["index"] == [1] and f["values"]["k_pst"] == 1e6 and f["result_code"] != 0
    assert "maximum number of solver steps" in f["reason"]
    assert f["t_reached"] < 0.05
    assert all(r == "" for k, r in enumerate(res["reasons"]) if k != 1)
    ok = z["codes_sharded"] == 0
    assert np.all(np.isfinite(z["y_sharded"][ok]))
    # Resume after losing chunk 1: chunk 0 comes from disk, only chunk 1 is solved again.
    assert res["meta_resumed"]["chunks_loaded"] == 1 and res["meta_resumed"]["chunks_computed"] == 1
    np.testing.assert_array_equal(z["y_resumed"], z["y_sharded"])


def test_grid_is_labelled_saved_and_resumed(worker):
    """A 2 x 3 grid over (k_pst, V_d), run by the sharding job: labels, file round trip, a rerun
    that solves nothing, and a different sweep refused in the same directory."""
    res = worker("sharding")
    g = sw.load(f"{res['_dir']}/grid")
    assert g.axes == ("k_pst", "V_d") and g.shape == (2, 3) and g.names == ("k_pst", "V_d")
    assert g.y.shape == (2, 3, 11, 3) and np.all(g.ok)
    np.testing.assert_array_equal(g.coords["V_d"], [4e-4, 8e-4, 1.6e-3])
    np.testing.assert_array_equal(g.lam[1, 2], [3000.0, 1.6e-3])
    x_end = g.state("x_pst")[..., -1]
    assert np.all(np.diff(x_end, axis=1) < 0)  # a larger dead volume fills more slowly
    sel = g.sel(k_pst=3000.0, V_d=8e-4)
    np.testing.assert_array_equal(sel["y"], g.y[1, 1])
    assert res["grid_meta"]["chunks_computed"] == 2
    assert res["grid_again_meta"]["chunks_computed"] == 0
    assert res["grid_again_meta"]["chunks_loaded"] == res["grid_meta"]["n_chunks"] == 2
    np.testing.assert_array_equal(np.load(f"{res['_dir']}/grid_again.npz")["y"], g.y)
    assert "different sweep" in res["grid_refused"]


def test_invalid_member_is_named_before_any_solve():
    m2 = epcjax.make_model("m2")
    with pytest.raises(ValueError, match=r"member 2 \(V_d=-0.001\).*V_d must be > 0"):
        sw.sweep(m2, "m2-disengage-max", members=[{"V_d": 1e-3}, {"V_d": 2e-3}, {"V_d": -1e-3}], progress=False)
    with pytest.raises(KeyError, match="unknown parameter 'Vd'"):
        sw.sweep(m2, "m2-disengage-max", grid={"Vd": [1e-3]}, progress=False)


@settings(max_examples=50, deadline=None)
@given(st.floats(1e-6, 1.0), st.floats(1.0, 10.0), st.integers(1, 50), st.booleans())
def test_grid_spec_parses_ranges(lo, factor, n, log):
    hi = lo * factor
    spec = f"V_d={lo!r}:{hi!r}:{n}" + (":log" if log else "")
    g = sw.grid_from_spec([spec])
    v = g["V_d"]
    assert v.size == n and v[0] == pytest.approx(lo) and v[-1] == pytest.approx(hi if n > 1 else lo)
    assert np.all(np.diff(v) >= -1e-12 * hi)
    if n > 1 and log:  # equal ratios: constant steps of log(v)
        np.testing.assert_allclose(np.diff(np.log(v)), np.log(hi / lo) / (n - 1), rtol=1e-9, atol=1e-12)
    elif n > 1:  # equal steps
        np.testing.assert_allclose(np.diff(v), (hi - lo) / (n - 1), rtol=1e-9, atol=1e-12 * hi)


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("V_d=1e-4:1e-3:0", r"'V_d=1e-4:1e-3:0': n must be an integer >= 1, got 0"),
        ("V_d=1e-4:1e-3:-3", r"n must be an integer >= 1, got -3"),
        ("V_d=1e-4:1e-3:2.5", r"n must be an integer >= 1, got '2.5'"),
        ("V_d=0:1e-3:5:log", r"a log range needs lo > 0 and hi > 0, got lo = 0\.0"),
        ("V_d=-1e-4:1e-3:5:log", r"a log range needs lo > 0 and hi > 0, got lo = -0\.0001"),
        ("V_d=1e-4:0:5:log", r"a log range needs lo > 0 and hi > 0.*hi = 0\.0"),
        ("V_d=1e-4:1e-3:5:lin", r"the only range suffix is ':log', got 'lin'"),
        ("V_d 1e-4:1e-3:5", r"must look like NAME=lo:hi:n or NAME=v1,v2,..., got 'V_d 1e-4:1e-3:5'"),
        ("V_d1e-4,1e-3", r"must look like NAME=lo:hi:n"),
        ("V_d=1e-4:1e-3", r"range needs lo:hi:n\[:log\]"),
        ("V_d=a:1e-3:5", r"lo must be a number, got 'a'"),
        ("V_d=1e-4:inf:5", r"hi must be finite, got 'inf'"),
        ("V_d=1e-4,,1e-3", r"each value must be a number, got ''"),
        ("V_d=1e-4,nan", r"each value must be finite, got 'nan'"),
    ],
)
def test_grid_spec_rejects_malformed_axes(spec, match):
    with pytest.raises(ValueError, match=match):
        sw.grid_from_spec([spec])
    with pytest.raises(ValueError, match=r"axis 'V_d' is given twice"):
        sw.grid_from_spec(["V_d=1e-4,2e-4", "V_d=3e-4"])

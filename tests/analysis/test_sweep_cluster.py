"""Sweeps on a local Dask cluster of 2 worker processes (the `cluster` job of _worker.py): equal to
the in-process sweeps bit for bit, a worker killed mid-run, a client killed and resumed from the
store, the store read in a fresh process, the exports, and resumes with other settings refused."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

import epcjax
from epcjax.analysis import sweep as sw
from _worker import M2_GRID, cluster_kwargs

FIELDS = ("y", "result_code", "num_steps", "t_reached")


def _arrays(res, name):
    z = np.load(f"{res['_dir']}/result.npz")
    return {k: z[f"{name}_{k}"] for k in FIELDS}


def _assert_same(res, a, b):
    x, y = _arrays(res, a), _arrays(res, b)
    for k in FIELDS:
        np.testing.assert_array_equal(x[k], y[k], err_msg=f"{a} != {b} in {k}")  # bit for bit (NaN == NaN)


def test_cluster_sweep_equals_in_process_bit_for_bit(worker):
    res = worker("cluster")
    _assert_same(res, "ip2", "d2")  # M2, a list of 8 members in 4 chunks
    _assert_same(res, "ipg", "dg")  # M2, a 2 x 3 grid in 4 blocks of (1, 2)
    _assert_same(res, "ip0", "d0")  # M0
    assert res["reasons"]["d2"] == res["reasons"]["ip2"] and res["reasons"]["d0"] == res["reasons"]["ip0"]
    d2 = res["meta"]["d2"]
    assert len(d2["workers"]) == 2 and sum(d2["workers"].values()) == 4  # both workers solved chunks
    assert sorted(t["chunk"] for t in d2["tasks"]) == [0, 1, 2, 3] and all(t["solved"] for t in d2["tasks"])
    assert d2["chunks_computed"] == 4 and d2["chunks_loaded"] == 0
    # The failed member is collected per member, with diffrax's reason, as in process.
    reasons = res["reasons"]["d2"]
    assert "maximum number of solver steps" in reasons[1]
    assert [k for k, r in enumerate(reasons) if r] == [1]
    assert _arrays(res, "d2")["result_code"][1] != 0


def test_cluster_worker_killed_mid_run_costs_only_its_chunk(worker):
    res = worker("cluster")
    pid, key = res["killed"].split()
    assert int(pid) in res["pids_before"] and key.startswith("epcjax-sweep")
    meta = res["meta"]["killed"]
    assert meta["chunks_computed"] == 4
    assert all(t["pid"] != int(pid) for t in meta["tasks"])  # the lost task ran again on a live worker
    _assert_same(res, "ip2", "killed")
    assert res["reasons"]["killed"] == res["reasons"]["ip2"]


def test_cluster_client_stopped_resumes_only_missing_chunks(worker):
    """The client killed (SIGKILL, a separate process) while writing its 3rd chunk (garbage in
    that chunk's p_ch, no done flag); the restarted sweep, on the cluster, loads the 2 done chunks
    and solves the other 2."""
    res = worker("cluster")
    assert res["client_returncode"] == -9  # killed by SIGKILL, not an orderly exit
    assert res["stopped_after"] == 2
    meta = res["meta"]["resumed"]
    assert meta["chunks_loaded"] == 2 and meta["chunks_computed"] == 2
    assert sorted(t["chunk"] for t in meta["tasks"]) == [2, 3]
    _assert_same(res, "ip2", "resumed")
    again = sw.load(f"{res['_dir']}/resumed.zarr")
    assert again.meta["chunks_done"] == again.meta["n_chunks"] == 4


def test_cluster_store_opens_in_a_fresh_process(worker):
    """xarray alone (no epcjax) reads the store the workers wrote: dims, coordinates, units,
    attributes, values."""
    res = worker("cluster")
    store = f"{res['_dir']}/grid-dask.zarr"
    code = f"""
import json, sys
import xarray as xr
ds = xr.open_zarr({store!r})
print(json.dumps({{"epcjax": "epcjax" in sys.modules, "dims": dict(ds.sizes), "coords": sorted(ds.coords),
    "k_pst": ds.k_pst.values.tolist(), "V_d": ds.V_d.values.tolist(), "t": ds.t.values.tolist(),
    "units": {{k: v.attrs.get("units") for k, v in ds.variables.items()}},
    "dims_of": {{k: list(v.dims) for k, v in ds.variables.items()}},
    "attrs": {{k: ds.attrs[k] for k in ("model", "scenario", "key", "solver", "epcjax_version")}},
    "done": ds.chunk_done.values.tolist(), "x_pst": ds.x_pst.values.tolist()}}))
"""
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout.strip().splitlines()[-1])
    assert not got["epcjax"]
    assert got["dims"] == {"k_pst": 2, "V_d": 3, "t": 11, "chunk": 4}
    assert got["k_pst"] == M2_GRID["k_pst"] and got["V_d"] == M2_GRID["V_d"]
    np.testing.assert_allclose(got["t"], np.linspace(0.0, 0.05, 11), rtol=0, atol=1e-15)
    assert {"k_pst", "V_d", "t"} <= set(got["coords"])
    units = got["units"]
    assert [units[k] for k in ("p_ch", "v_pst", "x_pst", "t", "t_reached")] == ["Pa", "m/s", "m", "s", "s"]
    assert (units["k_pst"], units["V_d"]) == ("N s/m", "m^3")
    assert got["dims_of"]["p_ch"] == ["k_pst", "V_d", "t"] and got["dims_of"]["result_code"] == ["k_pst", "V_d"]
    meta = res["meta"]["dg"]
    assert got["attrs"] == {"model": "m2", "scenario": "m2-disengage-max", "key": meta["key"], "solver": "tsit5",
                            "epcjax_version": epcjax.__version__}  # fmt: skip
    assert got["done"] == [True] * 4
    np.testing.assert_array_equal(np.asarray(got["x_pst"]), _arrays(res, "dg")["y"][..., 2])


def test_cluster_store_exports_round_trip(worker, tmp_path):
    """load(store) == the sweep; netCDF (xarray and load) and .mat (scipy) keep every value."""
    import scipy.io
    import xarray as xr

    res = worker("cluster")
    for store, name in (("grid-dask.zarr", "dg"), ("m2-dask.zarr", "d2")):
        r = sw.load(f"{res['_dir']}/{store}")
        ref = _arrays(res, name)
        for k in FIELDS:
            np.testing.assert_array_equal(getattr(r, k), ref[k])
        nc = r.to_netcdf(tmp_path / f"{name}.nc")
        with xr.open_dataset(nc, engine="scipy") as ds:
            np.testing.assert_array_equal(ds["p_ch"].values, r.state("p_ch"))
            np.testing.assert_array_equal(ds["result_code"].values, r.result_code)
            assert ds["p_ch"].attrs["units"] == "Pa" and ds.attrs["key"] == r.meta["key"]
        back = sw.load(nc)
        assert back.axes == r.axes and back.names == r.names
        for k in (*FIELDS, "lam"):
            np.testing.assert_array_equal(getattr(back, k), getattr(r, k))
        assert list(back.reason.reshape(-1)) == list(r.reason.reshape(-1))
        mat = scipy.io.loadmat(r.to_mat(tmp_path / f"{name}.mat"))
        for s in r.state_names:
            np.testing.assert_array_equal(mat[s], r.state(s))
        np.testing.assert_array_equal(mat["t"].reshape(-1), r.t)
        np.testing.assert_array_equal(mat["num_steps"].reshape(r.shape), r.num_steps)
        assert str(mat["units"]["p_ch"][0, 0][0]) == "Pa"
    failed = [str(x[0]) if x.size else "" for x in mat["reason"].reshape(-1)]
    assert "maximum number of solver steps" in failed[1] and failed[0] == ""


def _other_model(m2, kw):
    return epcjax.M2(params=epcjax.params.replace(m2.params, A_pst=0.025), smoothing=m2.smoothing), kw


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (lambda m, kw: (m, {**kw, "t1": 0.04}), "t1: 0.05 in the store, 0.04 here"),
        (lambda m, kw: (m, {**kw, "config": epcjax.SolverConfig(solver="tsit5", max_steps=300, rtol=1e-5)}),
         "solver.rtol: 1e-06 in the store, 1e-05 here"),
        (lambda m, kw: (m, {**kw, "chunk_size": 3}), "chunk_block: [2] in the store, [3] here"),
        (_other_model, "parameters.A_pst: 0.0227 in the store, 0.025 here"),
        (lambda m, kw: (m, {**kw, "members": [{"k_pst": 2251.38, "V_d": 5.6e-4}] * 8}),
         "the values of V_d differ; the values of k_pst differ"),
    ],
)
def test_cluster_resume_with_other_settings_is_refused(worker, tmp_path, change, named):
    res = worker("cluster")
    (m2, s2, kw2), _ = cluster_kwargs()
    store = tmp_path / "m2.zarr"
    shutil.copytree(f"{res['_dir']}/m2-dask.zarr", store)
    before = {str(p.relative_to(store)): p.stat().st_mtime_ns for p in store.rglob("*")}
    model, kw = change(m2, kw2)
    with pytest.raises(sw.StoreMismatchError, match="holds a different sweep") as err:
        sw.sweep(model, s2, out=store, **kw)
    assert named in str(err.value)
    assert {str(p.relative_to(store)): p.stat().st_mtime_ns for p in store.rglob("*")} == before  # untouched


def test_cluster_cli_refuses_a_store_of_another_sweep(worker, tmp_path, capsys):
    from epcjax.cli import main

    res = worker("cluster")
    out = tmp_path / "out"
    shutil.copytree(f"{res['_dir']}/m2-dask.zarr", out / "sweep.zarr")
    members = tmp_path / "members.json"
    members.write_text(json.dumps(cluster_kwargs()[0][2]["members"]))
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--members", str(members), "--t1", "0.04", "--n-save", "11", "--chunk-size", "2",
              "--solver", "tsit5", "--out", str(out), "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and err[0].startswith("epcjax sweep: error: argument --out:")
    assert "t1: 0.05 in the store, 0.04 here" in err[0] and "solver.max_steps: 300 in the store" in err[0]
    assert sorted(p.name for p in out.iterdir()) == ["sweep.zarr"]

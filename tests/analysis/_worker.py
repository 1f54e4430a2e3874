"""Background jobs of the analysis tests (see conftest.py): ``python _worker.py JOB OUT_DIR``.

Each job computes and writes its arrays to OUT_DIR (``result.npz``) and a summary
(``result.json``); the assertions are in the tests. ``cluster`` runs the Dask sweeps on a local
cluster of two worker processes (spawned: they re-import this module, whose top level is only
imports and constants). ``sharding`` must run with
``XLA_FLAGS=--xla_force_host_platform_device_count=2`` set before JAX is imported (the parent
test process sets it in this process's environment).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path


def m0(out: Path) -> dict:
    """M0, two parameters: forward (Tsit5 1e-10) and central differences (1e-12), then the
    identification; the sensitivity equation runs in its own job (`m0_equation`)."""
    import jax.numpy as jnp
    import numpy as np

    from epcjax.analysis import sensitivity as sens

    m0, pr, tight, fd_cfg = _m0_problem()
    res, wall = {}, {}
    for meth in ("forward", "fd"):
        t = time.perf_counter()
        if meth == "fd":
            res[meth] = sens.finite_difference(pr, fd_cfg, primal="forward")
        else:
            res[meth] = sens.sensitivity(pr, meth, tight)
        wall[meth] = time.perf_counter() - t
    np.savez(out / "result.npz", lam=res["forward"].lam, y=res["forward"].y, scale=m0.state_scale,
             **{f"S_{k}": r.S for k, r in res.items()})  # fmt: skip
    # Identification of the same two UK parameters from M0's own noise-free outputs (2.69) on the
    # same horizon: the data and every fit evaluation go through the forward-mode executable above.
    from epcjax.analysis import identify as idf

    t = time.perf_counter()
    nominal = dict(zip(pr.names, np.asarray(pr.nominal).tolist()))
    truth = {"alpha": nominal["alpha"] * 0.95, "R_mag": nominal["R_mag"] * 1.06}
    data = idf.synthetic_dataset(pr, truth, noise=False, config=tight)
    fit = idf.fit(pr, idf.MeasurementResidual(jnp.asarray(data.y), jnp.asarray(data.sigma)), truth=truth,
                  config=tight, max_iter=20, gtol=1e-6, progress=False)  # fmt: skip
    wall["identify"] = time.perf_counter() - t
    return {"wall_s": wall, "state_names": list(m0.state_names), "param_names": list(pr.names),
            "num_steps": {k: r.num_steps for k, r in res.items()}, "identify": fit.as_dict(),
            "identify_truth": truth, "identify_start": nominal}  # fmt: skip


def _m0_problem():
    import epcjax
    from epcjax.analysis import sensitivity as sens

    m0 = epcjax.make_model("m0")
    # The valves switch on at 50 ms: currents rise, armatures lift, the chamber starts to fill.
    pr = sens.make_problem(m0, "disengage-both", ("alpha", "R_mag"), t0=0.045, t1=0.058, n_save=27)
    tight = epcjax.SolverConfig(solver="tsit5", rtol=1e-10, atol=1e-10)
    fd_cfg = epcjax.SolverConfig(solver="tsit5", rtol=1e-12, atol=1e-12)
    return m0, pr, tight, fd_cfg


def m0_equation(out: Path) -> dict:
    """The M0 problem of `m0` by the sensitivity equation (4.38), Tsit5 1e-10."""
    import numpy as np

    from epcjax.analysis import sensitivity as sens

    _, pr, tight, _ = _m0_problem()
    t = time.perf_counter()
    r = sens.sensitivity(pr, "equation", tight)
    np.savez(out / "result.npz", S_equation=r.S)
    return {"wall_s": time.perf_counter() - t, "num_steps": r.num_steps}


def m2(out: Path) -> dict:
    """M2: the three ways to S on the first 50 ms of m2-disengage-max (six parameters of Fig. 4.2),
    a reverse-mode gradient, the CLI file layout, and the working-tolerance indices of both runs."""
    import jax.numpy as jnp
    import numpy as np

    import epcjax
    from epcjax.analysis import sensitivity as sens

    sys.path.insert(0, str(Path(__file__).parent))
    from analysis_helpers import FD_TIGHT, GRAD_SCALE, N_SAVE, TIGHT, WORKING

    m = epcjax.make_model("m2")
    pr = sens.make_problem(m, "m2-disengage-max", sens.FIG42_PARAMS, t1=0.05, n_save=N_SAVE)
    res = {"forward": sens.sensitivity(pr, "forward", TIGHT), "equation": sens.sensitivity(pr, "equation", TIGHT),
           "fd": sens.finite_difference(pr, FD_TIGHT, primal="forward")}  # fmt: skip
    res["forward"].save(out / "cli")
    scale = jnp.asarray(GRAD_SCALE)

    def objective(traj):  # mean squared scaled state along the trajectory
        return jnp.mean((traj.y / scale) ** 2)

    value, grad = sens.gradient(pr, objective, TIGHT)
    normed = {}
    for scenario in ("m2-disengage-max", "m2-engage-max"):  # full horizon, same executable (N_SAVE)
        q = sens.make_problem(m, scenario, sens.FIG42_PARAMS, n_save=N_SAVE)
        normed[scenario] = sens.sensitivity(q, "forward", WORKING).normed_dict()
    np.savez(out / "m2.npz", t=res["forward"].t, lam=res["forward"].lam, y=res["forward"].y, scale=m.state_scale,
             **{f"S_{k}": r.S for k, r in res.items()}, **{f"code_{k}": r.result_code for k, r in res.items()})  # fmt: skip
    return {"gradient_value": float(value), "gradient": np.asarray(grad).tolist(), "normed_working": normed}


def m1(out: Path) -> None:
    """M1 disengage-both 40-120 ms, three UK parameters: forward, equation, central differences."""
    import numpy as np

    import epcjax
    from epcjax.analysis import sensitivity as sens

    sys.path.insert(0, str(Path(__file__).parent))
    from analysis_helpers import FD_TIGHT, M1_NAMES, N_SAVE_M1, TIGHT

    m = epcjax.make_model("m1")
    pr = sens.make_problem(m, "disengage-both", M1_NAMES, t0=0.04, t1=0.12, n_save=N_SAVE_M1)
    res = {"forward": sens.sensitivity(pr, "forward", TIGHT), "equation": sens.sensitivity(pr, "equation", TIGHT),
           "fd": sens.finite_difference(pr, FD_TIGHT, primal="forward")}  # fmt: skip
    np.savez(out / "m1.npz", t=res["forward"].t, lam=res["forward"].lam, y=res["forward"].y, scale=m.state_scale,
             **{f"S_{k}": r.S for k, r in res.items()}, **{f"code_{k}": r.result_code for k, r in res.items()})  # fmt: skip


def sharding(out: Path) -> dict:
    """The same sweep on 2 forced CPU devices and on 1 (NPZ files and a Zarr store); then a resume
    after losing a chunk file; a grid in a Zarr store, resumed and refused."""
    import os

    import jax
    import numpy as np

    import epcjax
    from epcjax.analysis.sweep import sweep

    devices = jax.devices()
    m2 = epcjax.make_model("m2")
    cfg = epcjax.SolverConfig(solver="tsit5", max_steps=300)  # the stiff k_pst = 1e6 member runs out
    members = [{"k_pst": k, "V_d": v} for k, v in
               [(2251.38, 5.6e-4), (1e6, 5.6e-4), (3000.0, 1e-3), (2000.0, 3e-4), (2251.38, 2e-3),
                (1500.0, 8e-4), (2600.0, 4e-4), (2251.38, 1.5e-3)]]  # fmt: skip
    kw = dict(members=members, t1=0.05, n_save=11, config=cfg, chunk_size=4, progress=False)
    a = sweep(m2, "m2-disengage-max", out=out / "sharded", format="npz", devices=devices, **kw)
    b = sweep(m2, "m2-disengage-max", out=out / "single", devices=devices[:1], **kw)
    os.remove(out / "sharded" / "chunks" / "chunk-00001.npz")
    c = sweep(m2, "m2-disengage-max", out=out / "sharded", format="npz", devices=devices, **kw)
    # A labelled grid through the same (sharded, 4-member, same names) executable, saved for the tests.
    grid = {"k_pst": [1500.0, 3000.0], "V_d": [4e-4, 8e-4, 1.6e-3]}
    g = sweep(m2, "m2-disengage-max", grid=grid, out=out / "grid", devices=devices, **{**kw, "members": None})
    g2 = sweep(m2, "m2-disengage-max", grid=grid, out=out / "grid", devices=devices, **{**kw, "members": None})
    try:
        sweep(m2, "m2-disengage-max", grid={"k_pst": [1500.0], "V_d": [4e-4]}, out=out / "grid", devices=devices,
              **{**kw, "members": None})
        refused = ""
    except ValueError as err:
        refused = str(err)
    dask_imported = sorted(m for m in ("dask", "distributed") if m in sys.modules)  # by the in-process sweeps
    np.savez(out / "grid_again.npz", y=g2.y)
    np.savez(out / "result.npz", y_sharded=a.y, y_single=b.y, y_resumed=c.y, codes_sharded=a.result_code,
             codes_single=b.result_code, codes_resumed=c.result_code)  # fmt: skip
    t = time.perf_counter()
    m1(out)  # the M1 sensitivity checks share this process (one JAX start-up less)
    m1_wall = time.perf_counter() - t
    return {"m1_wall_s": m1_wall, "n_devices": len(devices), "platform": devices[0].platform, "meta_sharded": a.meta, "meta_single": b.meta,
            "meta_resumed": c.meta, "failed": a.failed(), "reasons": [str(r) for r in a.reason],
            "grid_meta": g.meta, "grid_again_meta": g2.meta, "grid_refused": refused,
            "dask_imported": dask_imported}  # fmt: skip


# The sweeps of the `cluster` job: M2 (the stiff k_pst = 1e6 member runs out of Tsit5 steps) and
# M0 on a 5 ms horizon, two members per chunk (one executable per model in every process; M0 is
# one chunk, so that only one worker compiles it).
M2_MEMBERS = [(2251.38, 5.6e-4), (1e6, 5.6e-4), (3000.0, 1e-3), (2000.0, 3e-4), (2251.38, 2e-3), (1500.0, 8e-4),
              (2600.0, 4e-4), (2251.38, 1.5e-3)]  # (k_pst, V_d)  # fmt: skip
M2_GRID = {"k_pst": [1500.0, 3000.0], "V_d": [4e-4, 8e-4, 1.6e-3]}
M0_MEMBERS = [(0.6, 1.2e7), (0.55, 1.3e7)]  # (alpha, R_mag)


def cluster_kwargs():
    """(model, scenario, keyword arguments) of the cluster job's M2 and M0 sweeps."""
    import epcjax

    m2kw = dict(members=[{"k_pst": k, "V_d": v} for k, v in M2_MEMBERS], t1=0.05, n_save=11, chunk_size=2,
                config=epcjax.SolverConfig(solver="tsit5", max_steps=300), progress=False)  # fmt: skip
    m0kw = dict(members=[{"alpha": a, "R_mag": r} for a, r in M0_MEMBERS], t0=0.045, t1=0.05, n_save=11,
                chunk_size=2, config=epcjax.SolverConfig(solver="tsit5"), progress=False)  # fmt: skip
    return (epcjax.make_model("m2"), "m2-disengage-max", m2kw), (epcjax.make_model("m0"), "disengage-both", m0kw)


def client_killed(out: Path) -> dict:
    """The client of a sweep killed (SIGKILL) while it writes its 3rd chunk: that chunk's p_ch
    holds garbage and its done flag stays unset. The sweep runs in this process, on the M2
    members of `cluster_kwargs`, into OUT/resumed.zarr (compiled executables from OUT/jax-cache)."""
    import os
    import signal

    import numpy as np
    import zarr

    from epcjax.analysis import _sweep_store
    from epcjax.analysis.sweep import sweep

    (m2, s2, kw2), _ = cluster_kwargs()
    original = _sweep_store.ZarrStore.write
    calls = []

    def write(self, c, region, idx, arrays, state_names):
        if len(calls) == 2:
            g = zarr.open_group(str(self.path), mode="r+")
            g[state_names[0]][region] = np.full(g[state_names[0]][region].shape, 1e30)
            os.kill(os.getpid(), signal.SIGKILL)
        calls.append(c)
        original(self, c, region, idx, arrays, state_names)

    _sweep_store.ZarrStore.write = write
    sweep(m2, s2, out=out / "resumed.zarr", compile_cache=str(out / "jax-cache"), **kw2)
    return {"not": "reached"}


def cluster(out: Path) -> dict:
    """Sweeps on a LocalCluster of 2 worker processes against the same sweeps in this process (M2
    members, M2 grid, M0), a worker killed mid-run, a client killed after 2 chunks and resumed on
    the cluster. Arrays go to OUT/result.npz, the stores stay in OUT."""
    import os
    import signal
    import threading

    import numpy as np
    from distributed import Client, LocalCluster, WorkerPlugin

    from epcjax.analysis.sweep import sweep

    (m2, s2, kw2), (m0, s0, kw0) = cluster_kwargs()
    cache = str(out / "jax-cache")

    class KillOnce(WorkerPlugin):
        """SIGKILL the worker that starts the first sweep task after registration (once: a marker file)."""

        def __init__(self, marker):
            self.marker = marker

        def transition(self, key, start, finish, **kwargs):
            if finish != "executing" or not str(key).startswith("epcjax-sweep"):
                return
            try:
                fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                return
            os.write(fd, f"{os.getpid()} {key}".encode())
            os.close(fd)
            threading.Timer(0.02, os.kill, (os.getpid(), signal.SIGKILL)).start()

    t = time.perf_counter()
    ip2 = sweep(m2, s2, out=out / "m2-inproc.zarr", compile_cache=cache, **kw2)
    ipg = sweep(m2, s2, out=out / "grid-inproc.zarr", **{**kw2, "members": None, "grid": M2_GRID})
    ip0 = sweep(m0, s0, out=out / "m0-inproc.zarr", **kw0)
    # the client killed for real: a separate process, SIGKILLed while writing its 3rd chunk
    child = subprocess.run([sys.executable, __file__, "client_killed", str(out)], capture_output=True, text=True)
    import zarr

    stopped = int(np.sum(zarr.open_group(str(out / "resumed.zarr"), mode="r")["chunk_done"][:]))
    killed_rc = child.returncode
    wall = {"in_process": time.perf_counter() - t}
    t = time.perf_counter()
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as lc, \
            Client(lc) as client:  # fmt: skip
        wall["cluster_start"] = time.perf_counter() - t
        t = time.perf_counter()
        d2 = sweep(m2, s2, out=out / "m2-dask.zarr", client=client, compile_cache=cache, **kw2)
        dg = sweep(m2, s2, out=out / "grid-dask.zarr", client=client, **{**kw2, "members": None, "grid": M2_GRID})
        d0 = sweep(m0, s0, out=out / "m0-dask.zarr", client=client, **kw0)
        resumed = sweep(m2, s2, out=out / "resumed.zarr", client=client, **kw2)
        wall["dask"] = time.perf_counter() - t
        pids_before = sorted(client.run(os.getpid).values())
        client.register_plugin(KillOnce(str(out / "killed.txt")))
        t = time.perf_counter()
        killed = sweep(m2, s2, out=out / "m2-killed.zarr", client=client, **kw2)
        wall["killed"] = time.perf_counter() - t
    np.savez(out / "result.npz", **{f"{name}_{k}": getattr(r, k) for name, r in
             (("ip2", ip2), ("d2", d2), ("ipg", ipg), ("dg", dg), ("ip0", ip0), ("d0", d0), ("resumed", resumed),
              ("killed", killed)) for k in ("y", "result_code", "num_steps", "t_reached")})  # fmt: skip
    reasons = {name: [str(x) for x in r.reason.reshape(-1)] for name, r in
               (("ip2", ip2), ("d2", d2), ("ip0", ip0), ("d0", d0), ("killed", killed),
                ("resumed", resumed))}  # fmt: skip
    return {"wall_s": wall, "stopped_after": stopped, "client_returncode": killed_rc, "reasons": reasons, "pids_before": pids_before,
            "killed": (out / "killed.txt").read_text() if (out / "killed.txt").exists() else "",
            "meta": {name: r.meta for name, r in (("ip2", ip2), ("d2", d2), ("dg", dg), ("d0", d0),
                                                  ("resumed", resumed), ("killed", killed))}}  # fmt: skip


if __name__ == "__main__":
    job, out = sys.argv[1], Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    result = {"m0": m0, "m0_equation": m0_equation, "m2": m2, "sharding": sharding, "cluster": cluster,
              "client_killed": client_killed}[job](out)
    result["job_wall_s"] = time.perf_counter() - start
    (out / "result.json").write_text(json.dumps(result, indent=2, default=str) + "\n")

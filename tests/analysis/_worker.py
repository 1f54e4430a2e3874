"""Background jobs of the analysis tests (see conftest.py): ``python _worker.py JOB OUT_DIR``.

Each job computes and writes its arrays to OUT_DIR (``result.npz``) and a summary
(``result.json``); the assertions are in the tests. ``sharding`` must run with
``XLA_FLAGS=--xla_force_host_platform_device_count=2`` set before JAX is imported (the parent
test process sets it in this process's environment).
"""

from __future__ import annotations

import json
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
    """The same sweep on 2 forced CPU devices and on 1; then a resume after losing a chunk."""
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
    a = sweep(m2, "m2-disengage-max", out=out / "sharded", devices=devices, **kw)
    b = sweep(m2, "m2-disengage-max", out=out / "single", devices=devices[:1], **kw)
    os.remove(out / "sharded" / "chunks" / "chunk-00001.npz")
    c = sweep(m2, "m2-disengage-max", out=out / "sharded", devices=devices, **kw)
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
    np.savez(out / "grid_again.npz", y=g2.y)
    np.savez(out / "result.npz", y_sharded=a.y, y_single=b.y, y_resumed=c.y, codes_sharded=a.result_code,
             codes_single=b.result_code, codes_resumed=c.result_code)  # fmt: skip
    t = time.perf_counter()
    m1(out)  # the M1 sensitivity checks share this process (one JAX start-up less)
    m1_wall = time.perf_counter() - t
    return {"m1_wall_s": m1_wall, "n_devices": len(devices), "platform": devices[0].platform, "meta_sharded": a.meta, "meta_single": b.meta,
            "meta_resumed": c.meta, "failed": a.failed(), "reasons": [str(r) for r in a.reason],
            "grid_meta": g.meta, "grid_again_meta": g2.meta, "grid_refused": refused}  # fmt: skip


if __name__ == "__main__":
    job, out = sys.argv[1], Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    result = {"m0": m0, "m0_equation": m0_equation, "m2": m2, "sharding": sharding}[job](out)
    result["job_wall_s"] = time.perf_counter() - start
    (out / "result.json").write_text(json.dumps(result, indent=2, default=str) + "\n")

"""How the tuning values were chosen: vmapped grid searches of the closed loops on M2.

Each candidate runs both test sequences (one vmapped batch per test); candidates are ranked by
the number of the 18 spec entries of Table 5.1 they meet (`score`; |eps|_2 read as the mean
absolute error in % of X100, MODEL.md 7), then by chi (5.31).
``python -m epcjax.control.tuning lq|smc|hinf|smcfull|smc4 [DIR]`` prints the ranking and writes
it to ``DIR/tuning-<which>.json/.md`` (docs/control.md lists the grids and the results).
"""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np

from . import indices as I
from .sequences import engagement_test, step_test


def score(ind: dict) -> tuple[int, float]:
    """Ranking key of a candidate's indices: (spec entries met of the 18, chi with NaN as 0)."""
    return (sum(I.spec_pass(ind).values()), float(np.nan_to_num(ind["chi"])))


def evaluate_batch(make_loop, thetas, progress: bool = False) -> list[dict]:
    """All indices for every member of a vmapped batch of loops (both tests)."""
    from .loop import batch_simulate

    rs = batch_simulate(make_loop, thetas, step_test(), progress=progress, desc="step")
    re = batch_simulate(make_loop, thetas, engagement_test(), progress=progress, desc="engagement")
    return [I.all_indices(a.columns, b.columns) for a, b in zip(rs, re)]


def tune_smc(lams=(80.0, 150.0, 250.0), Gs=(100.0, 200.0, 300.0), ks=(0.02, 0.05), full: bool = False):
    """Grid over lambda [1/s], the boundary-layer gain G = a* k/Phi [1/s] and k [kg/s]."""
    from .. import make_model
    from .loop import ClosedLoop, DirectMassFlow
    from .smc import SlidingMode

    m2 = make_model("m2")
    a_star = 2.9147e5
    grid = np.array(list(itertools.product(lams, Gs, ks)))
    th = jnp.asarray(np.column_stack([grid[:, 0], grid[:, 2], a_star * grid[:, 2] / grid[:, 1]]))

    def make(t):
        return ClosedLoop(plant=m2, controller=SlidingMode(lam=t[0], k=t[1], phi=t[2], w_eq=float(full)),
                          allocator=DirectMassFlow())  # fmt: skip

    res = evaluate_batch(make, th)
    rows = [(score(r), dict(lam=g[0], G=g[1], k=g[2], phi=float(t[2])), r) for g, t, r in zip(grid, np.asarray(th), res)]
    return sorted(rows, key=lambda x: x[0], reverse=True)


def tune_smc_m0(name: str = "SMC4", grid=((150.0, 200.0, 1e-4), (80.0, 100.0, 2e-4), (80.0, 50.0, 2e-4),
                                              (50.0, 50.0, 3e-4))):  # fmt: skip
    """SMC on M0 (default SMC4: observer + 2 % noise) over (lambda [1/s], G [1/s], e_band [m]),
    k = 0.05 kg/s: one vmapped M0 batch per test (slow: the batch runs in lockstep)."""
    import equinox as eqx

    from .benchmark import make_loop

    base = make_loop(name)
    a_star = 2.9147e5
    g = np.asarray(grid, dtype=float)
    k = float(base.controller.k)
    th = jnp.asarray(np.column_stack([g[:, 0], a_star * k / g[:, 1], g[:, 2]]))

    def make(t):
        c = eqx.tree_at(lambda c: (c.lam, c.phi, c.e_band), base.controller, (t[0], t[1], t[2]))
        return eqx.tree_at(lambda lp: lp.controller, base, c)

    res = evaluate_batch(make, th)
    rows = [(score(r), dict(lam=q[0], G=q[1], e_band=q[2], k=k, phi=float(t[1])), r)
            for q, t, r in zip(g, np.asarray(th), res)]  # fmt: skip
    return sorted(rows, key=lambda x: x[0], reverse=True)


def tune_lq(q_ps=(0.0, 1e-14, 1e-13), q_vs=(0.0, 1e-2), q_xs=(1e2, 1e3, 1e4), q_zs=(1e4, 1e5, 1e6)):
    """Grid over the diagonal of Q (SI units, R = 1)."""
    from .. import make_model
    from .loop import ClosedLoop, DirectMassFlow
    from .lq import LQServo

    m2 = make_model("m2")
    grid = list(itertools.product(q_ps, q_vs, q_xs, q_zs))
    designs = [LQServo.design(m2, Q=q) for q in grid]
    K = jnp.stack([d.K for d in designs])
    base = designs[0]

    def make(k):
        ctrl = LQServo(model=m2, K=k, x_op=base.x_op, Q=base.Q, R=base.R)
        return ClosedLoop(plant=m2, controller=ctrl, allocator=DirectMassFlow())

    res = evaluate_batch(make, K)
    rows = [(score(r), dict(Q=q, K=np.asarray(d.K).tolist()), r) for q, d, r in zip(grid, designs, res)]
    return sorted(rows, key=lambda x: x[0], reverse=True)


def tune_hinf(Xs=(0.0, 0.1, 0.3, 1.0, 2.0, 5.0, 10.0, 30.0)):
    """Grid over the anti-windup gain X of Fig. 5.7."""
    import equinox as eqx

    from .. import make_model
    from .hinf import HInfController
    from .loop import ClosedLoop, DirectMassFlow

    m2 = make_model("m2")
    h = HInfController.design()

    def make(x):
        return ClosedLoop(plant=m2, controller=eqx.tree_at(lambda c: c.X, h, x), allocator=DirectMassFlow())

    res = evaluate_batch(make, jnp.asarray(Xs))
    rows = [(score(r), dict(X=x), r) for x, r in zip(Xs, res)]
    return sorted(rows, key=lambda x: x[0], reverse=True)


def _print(rows, n=10):
    for sc, par, ind in rows[:n]:
        short = {k: round(v, 3) for k, v in ind.items()}
        print(sc[0], round(float(sc[1]), 3), par, short)


def write(rows, which: str, out_dir) -> list:
    """The ranking as ``tuning-<which>.json`` and ``.md`` in ``out_dir``."""
    from pathlib import Path

    from ..io import write_json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple, np.ndarray)):
            return [clean(x) for x in np.asarray(v).tolist()] if not isinstance(v, tuple) else [clean(x) for x in v]
        if isinstance(v, (float, np.floating)):
            return float(v) if np.isfinite(v) else None
        return v

    recs = [{"spec_entries_met": int(sc[0]), "chi": clean(float(ind["chi"])), "params": clean(par),
             "indices": clean(ind)} for sc, par, ind in rows]  # fmt: skip
    j = write_json(out / f"tuning-{which}.json", {"which": which, "ranking": recs})
    lines = [f"# Tuning grid `{which}` (epcjax.control.tuning, both tests)", "",
             "| rank | spec entries met (of 18) | chi | parameters |", "|---|---|---|---|"]  # fmt: skip
    for k, r in enumerate(recs, start=1):
        par = {kk: v for kk, v in r["params"].items() if kk != "K"}
        chi = "-" if r["chi"] is None else f"{r['chi']:.3f}"
        lines.append(f"| {k} | {r['spec_entries_met']} | {chi} | {par} |")
    (out / f"tuning-{which}.md").write_text("\n".join(lines) + "\n")
    return [j, out / f"tuning-{which}.md"]


if __name__ == "__main__":
    import sys
    import warnings

    warnings.filterwarnings("ignore")
    which = sys.argv[1] if len(sys.argv) > 1 else "smc"
    rows = {"smc": tune_smc, "smcfull": lambda: tune_smc(full=True), "lq": tune_lq, "hinf": tune_hinf,
            "smc4": tune_smc_m0}[which]()
    _print(rows)
    if len(sys.argv) > 2:
        print("wrote", *write(rows, which, sys.argv[2]))

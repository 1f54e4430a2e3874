"""Where M0's solver steps go, and what would take fewer of them at the batch's accuracy.

    python bench/m0_steps.py [--tol 2e-6] [--sets 16]

Nothing here is timed: step counts and errors are deterministic, so this can run beside other
work. Three measurements on the `clutching` scenario (bench/batch_m0.py's workload):

1. **Steps by phase.** The nominal run at ``--tol`` through `diffrax.diffeqsolve` with epcjax's
   Rodas5P under the fused loop's own controller (`QuantisedPIDController`: the same decisions,
   so nearly the same steps; both counts are reported), saving every accepted step. Each step is
   classed by its two end states, in the first phase that applies to some valve active over it
   (moving faster than 1 mm/s, or its current changing by 1 mA or more): ``stop`` (moving, within
   2 um of its open stop or beyond), ``seat`` (moving, within 2 um of its seat or below),
   ``transit`` (moving), ``current near 0`` (below 20 mA: the release of the power stage),
   ``current``; with no valve active ``piston stuck`` (|v_pst| < 1 mm/s) or ``chamber/piston``.
2. **The contact law.** The seat and stop contacts (Table 2.4: stiffness c_v, contact damping
   k_cv, MODEL.md's choice 400 N s/m) with other constants: the steps, and the difference of the
   trajectory from today's model (scaled RMS as bench/peers.py's error; today's own solver error
   at ``--tol`` against CVODES 1e-10 is the floor). The stiff, overdamped pairs approach an
   inelastic, rigid stop: what an event-driven treatment of the stops (the armature held at the
   stop, only its transit integrated) would compute.
3. **Tolerance at matched accuracy.** On ``--sets`` of batch_m0.py's parameter sets, each state's
   error (RMS over the output grid, in units of its scale, against CVODES at 1e-9), maximum and
   median over the sets, for CVODES at 1e-6 (the batch's yardstick) and epcjax at several
   tolerances; the loosest epcjax tolerance at which every state's maximum and median are at most
   CVODES' at 1e-6, and the slowest lane's steps there.

Writes bench/results/m0_steps.json and .md.
"""

from __future__ import annotations

import argparse

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import _wp
import epcjax
import peers
from _common import machine, write
from epcjax.solvers import _integrate, _prepare
from epcjax.solvers._config import make_solver
from epcjax.solvers._controller import QuantisedPIDController
from throughput import lambdas, member_solve

PHASES = ("stop", "seat", "transit", "current near 0", "current", "piston stuck", "chamber/piston")
# (k_cv [N s/m], c_v [N/m]): today's, more damping, softer and stiffer contacts, the rigid limit
CONTACTS = [(400.0, 1e7), (1000.0, 1e7), (2000.0, 1e7), (5000.0, 1e7), (400.0, 1e6), (400.0, 1e8),
            (1e4, 1e9), (3e4, 1e10), (1e5, 1e11)]  # fmt: skip
TOL_FACTORS = (1.0, 2.5, 5.0, 10.0)  # the scan's tolerances, in units of --tol


def accepted_steps(model, setup, tol: float):
    """(t [n+1], y [n+1, 16], steps, rejected) of the accepted steps of the nominal run."""
    cfg = epcjax.SolverConfig(rtol=tol, atol=tol)
    scale = jnp.asarray(model.state_scale, float)
    jumps = jnp.asarray(setup.inputs.jump_times(), float)
    m, solver = _prepare.for_rosenbrock(model, setup.inputs, 0.0, make_solver(cfg))
    ctrl = QuantisedPIDController(rtol=cfg.rtol, atol=cfg.atol, pcoeff=cfg.pcoeff, icoeff=cfg.icoeff, jump_ts=jumps,
                                  control=cfg.step_control)  # fmt: skip
    sol = diffrax.diffeqsolve(diffrax.ODETerm(_integrate._rhs), solver, 0.0, setup.t1, cfg.dt0,
                              jnp.asarray(setup.y0, float) / scale, args=(m, setup.inputs, scale),
                              saveat=diffrax.SaveAt(t0=True, steps=True), stepsize_controller=ctrl,
                              max_steps=cfg.max_steps, throw=False)  # fmt: skip
    t = np.asarray(sol.ts)
    ok = np.isfinite(t)
    return t[ok], np.asarray(sol.ys)[ok] * np.asarray(scale), int(sol.stats["num_steps"]), int(
        sol.stats["num_rejected_steps"])


def phase_of(y0, y1, x_lim2, i_v_pst: int) -> str:
    """The phase of a step from state y0 to y1 (module docstring); ``x_lim2`` [m] per valve,
    ``i_v_pst`` the index of v_pst in the state."""
    found = set()
    for j in range(4):
        i0, v0, x0 = y0[3 * j: 3 * j + 3]
        i1, v1, x1 = y1[3 * j: 3 * j + 3]
        vmax = max(abs(v0), abs(v1))
        if vmax < 1e-3 and abs(i1 - i0) < 1e-3:
            continue
        if vmax >= 1e-3 and max(x0, x1) > x_lim2[j] - 2e-6:
            found.add("stop")
        elif vmax >= 1e-3 and min(x0, x1) < 2e-6:
            found.add("seat")
        elif vmax >= 1e-3:
            found.add("transit")
        elif min(i0, i1) < 0.02:
            found.add("current near 0")
        else:
            found.add("current")
    if not found:
        found.add("piston stuck" if max(abs(y0[i_v_pst]), abs(y1[i_v_pst])) < 1e-3 else "chamber/piston")
    return next(p for p in PHASES if p in found)


def scaled_rms(y, y_ref):
    """Each state's RMS over the output grid (axis -2) of the difference in units of its scale
    (bench/peers.py's error before its maximum over the states)."""
    return np.sqrt(np.mean(((np.asarray(y) - np.asarray(y_ref)) / peers.SCALE["m0"]) ** 2, axis=-2))


def per_state(ys, refs) -> tuple[np.ndarray, np.ndarray]:
    """Each state's error (`scaled_rms`) over the sets: (max, median) [16]."""
    e = scaled_rms(ys, refs)
    return e.max(axis=0), np.median(e, axis=0)


def _e(v) -> str:
    return "failed" if v is None else f"{v:.1e}"


def _us(seconds) -> str:
    return "-" if seconds is None else f"{1e6 * seconds:.0f} us"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--tol", type=float, default=2e-6, help="the batch's tolerance (bench/batch_m0.py)")
    ap.add_argument("--sets", type=int, default=16)
    args = ap.parse_args(argv)
    mach = machine()
    model = epcjax.make_model("m0")
    setup = epcjax.get_scenario("clutching").setup("m0")
    names = list(model.state_names)
    P = model.params
    x_lim2 = [float(v.x_lim2) for v in (P.small, P.big, P.small, P.big)]

    # 1. steps by phase
    t, y, n_steps, n_rej = accepted_steps(model, setup, args.tol)
    dt = np.diff(t)
    labels = [phase_of(y[k], y[k + 1], x_lim2, names.index("v_pst")) for k in range(len(dt))]
    phases = {p: {"steps": int(sum(lab == p for lab in labels)),
                  "median_dt_s": float(np.median([d for d, lab in zip(dt, labels) if lab == p]))
                  if p in labels else None,
                  "time_s": float(sum(d for d, lab in zip(dt, labels) if lab == p))} for p in PHASES}  # fmt: skip
    print(f"steps {n_steps} ({n_rej} rejected)", flush=True)

    # 2. the contact law (today's first: its run is also the fused loop's step count of part 1)
    ref = peers.CasadiPeer("m0", rtol=1e-10, atol=1e-10).solve().y
    cfg = epcjax.SolverConfig(rtol=args.tol, atol=args.tol)

    @jax.jit
    def run(k_cv, c_v):
        p = epcjax.params.replace(P, k_cv_s=k_cv, k_cv_b=k_cv, c_v_s=c_v, c_v_b=c_v)
        tr = epcjax.solve(eqx.tree_at(lambda mm: mm.params, model, p), setup.inputs, setup.y0, setup.t1,
                          n_save=peers.N_SAVE, config=cfg, throw=False)  # fmt: skip
        return tr.y, tr.num_steps, tr.num_rejected, tr.result_code

    runs = [run(k_cv, c_v) for k_cv, c_v in CONTACTS]
    y_today, fused_steps, _, code_today = runs[0]
    if int(code_today) != 0:
        raise SystemExit(f"m0_steps.py: error: today's model failed on clutching at {args.tol:g} (result {int(code_today)})")
    floor = scaled_rms(y_today, ref)
    valves = [k for k, n in enumerate(names) if n.split("_")[-1] in ("sl", "bl", "se", "be")]
    contacts = []
    for (k_cv, c_v), (yk, s, r, code) in zip(CONTACTS, runs):
        d = scaled_rms(yk, y_today)
        ok = int(code) == 0  # a failed run's trajectory is not compared: its differences are None

        def diff(v):
            return float(v) if ok else None

        contacts.append({"k_cv": k_cv, "c_v": c_v, "zeta": k_cv / (2.0 * np.sqrt(c_v * float(P.small.m))),
                         "zeta_big": k_cv / (2.0 * np.sqrt(c_v * float(P.big.m))),
                         "steps": int(s), "rejected": int(r), "result": int(code),
                         "diff_p_ch": diff(d[names.index("p_ch")]), "diff_x_pst": diff(d[names.index("x_pst")]),
                         "diff_v_pst": diff(d[names.index("v_pst")]), "diff_valves": diff(d[valves].max())})  # fmt: skip
        print(f"contact k_cv {k_cv:g} c_v {c_v:g}: {int(s)} steps", flush=True)

    # 3. tolerance at matched accuracy
    lams = lambdas(args.sets)
    tight = peers.CasadiPeer("m0", rtol=1e-9, atol=1e-9, sens=peers.SENS_PARAMS)
    refs = np.array([tight.solve(lam=lam).y for lam in lams])
    cv = peers.CasadiPeer("m0", rtol=1e-6, atol=1e-6, sens=peers.SENS_PARAMS)
    cv_max, cv_med = per_state([cv.solve(lam=lam).y for lam in lams], refs)
    scan = []
    for tol in (f * args.tol for f in TOL_FACTORS):
        batch = jax.jit(jax.vmap(member_solve("m0", _wp.config("epcjax rodas5p", tol))))
        yb, codes, steps = batch(jnp.asarray(lams))
        mx, md = per_state(yb, refs)
        worse = [n for k, n in enumerate(names) if mx[k] > cv_max[k] or md[k] > cv_med[k]]
        scan.append({"tol": tol, "steps_max": int(np.max(steps)), "failures": int(np.sum(np.asarray(codes) != 0)),
                     "max": dict(zip(names, mx.tolist())), "median": dict(zip(names, md.tolist())),
                     "states_less_accurate_than_cvodes": worse})  # fmt: skip
        print(f"tol {tol:g}: {int(np.max(steps))} steps, less accurate than CVODES 1e-6 in {worse}", flush=True)
    matched = [s for s in scan if not s["states_less_accurate_than_cvodes"]]
    loosest = max(matched, key=lambda s: s["tol"]) if matched else None

    payload = {"machine": mach, "scenario": "clutching", "tol": args.tol, "sets": args.sets,
               "steps": n_steps, "rejected": n_rej, "steps_fused_loop": int(fused_steps),
               "accepted": len(dt), "phases": phases, "solver_error_floor": dict(zip(names, floor.tolist())),
               "contacts": contacts, "cvodes_1e-6": {"max": dict(zip(names, cv_max.tolist())),
                                                     "median": dict(zip(names, cv_med.tolist()))},
               "tolerance_scan": scan, "loosest_matched_tol": loosest["tol"] if loosest else None}  # fmt: skip
    lines = [
        f"Where M0's solver steps go (`clutching`, Rodas5P at {args.tol:g}; {mach['cpu']}, {mach['date']}). "
        "`python bench/m0_steps.py`. Nothing here is timed.", "",
        f"**Steps by phase** (the nominal run: {n_steps} steps, {n_rej} of them rejected; the fused loop takes "
        f"{int(fused_steps)}). Accepted steps by the phase of the valves over the step:", "",
        "| phase | accepted steps | share | median step | time covered |", "|---|---|---|---|---|",
        *[f"| {p} | {v['steps']} | {100 * v['steps'] / len(dt):.0f} % | "
          f"{_us(v['median_dt_s'])} | {v['time_s']:.3f} s |"
          for p, v in phases.items()], "",
        f"**The contact law** (Table 2.4's seat and stop; today's: k_cv 400 N s/m, c_v 1e7 N/m, damping ratio "
        f"{contacts[0]['zeta']:.2f} on the small valves, {contacts[0]['zeta_big']:.2f} on the big ones): steps and the "
        f"difference from today's model (scaled RMS over the grid; today's own solver error "
        f"at {args.tol:g}: p_ch {floor[names.index('p_ch')]:.1e}, x_pst {floor[names.index('x_pst')]:.1e}).", "",
        "| k_cv [N s/m] | c_v [N/m] | damping ratio (small valve) | steps (rejected) | p_ch | x_pst | v_pst "
        "| valves (max) |",
        "|---|---|---|---|---|---|---|---|",
        *[f"| {c['k_cv']:g} | {c['c_v']:g} | {c['zeta']:.2g} | {c['steps']} ({c['rejected']}) | "
          + " | ".join(_e(c[k]) for k in ("diff_p_ch", "diff_x_pst", "diff_v_pst", "diff_valves")) + " |"
          for c in contacts], "",
        f"**Tolerance at matched accuracy** ({args.sets} parameter sets of bench/batch_m0.py, each state's error "
        "against CVODES 1e-9, max and median over the sets, compared state by state with CVODES at 1e-6):", "",
        "| epcjax tolerance | slowest lane's steps | states less accurate than CVODES 1e-6 (max or median) |",
        "|---|---|---|",
        *[f"| {s['tol']:g} | {s['steps_max']} | {', '.join(s['states_less_accurate_than_cvodes']) or 'none'} |"
          for s in scan], "",
        "Loosest tolerance as accurate as CVODES 1e-6 in every state: "
        + ("none of those scanned." if loosest is None else f"{loosest['tol']:g}, the batch's own: none of the looser ones scanned."
           if loosest is scan[0] else f"{loosest['tol']:g} (the slowest lane's steps {loosest['steps_max']}, "
           f"{scan[0]['steps_max'] / loosest['steps_max']:.2f}x fewer than at {scan[0]['tol']:g})."),
    ]  # fmt: skip
    write("m0_steps", payload, "\n".join(lines) + "\n")
    return payload


if __name__ == "__main__":
    main()

"""Batch M0 against a CVODES loop, side by side, and where the batch's time goes.

    python bench/batch_m0.py [--batch 256] [--loop 16] [--rounds 3]

Each member runs the `clutching` scenario on M0 with the six `peers.SENS_PARAMS` perturbed by up
to +-10 % (uniform, seed 0, the same sets as bench/throughput.py), 1401 output points. In each
round, one after another: CasADi CVODES at rtol = atol 1e-6 over ``--loop`` of the sets (a Python
loop; runs per second do not depend on its length), and at 1e-7 and 1e-8, epcjax's plain
jitted solve looped over the same sets, and one ``jax.jit(jax.vmap(solve))`` call on ``--batch`` sets (both with
the default ``Rodas5P()``, whose W^-1 on M0 is the arrow inverse, and with ``Rodas5P(linear_solver="inverse")``,
LAPACK's dense 16x16), at the loosest
tolerance at which epcjax's nominal run is as accurate as CVODES at 1e-6
(`_wp.matched_tolerance`). Ratios are medians of the per-round ratios.

Where the time goes: the solver steps of each lane (epcjax) and of each CVODES solve, the cost of
one step per lane alone and inside the batch, and the lockstep factor (a vmapped while loop runs
until its slowest lane is done: every lane pays the slowest lane's step count). The first
``--loop`` lanes of the batch are compared with the CVODES loop's solves of the same sets.

Writes bench/results/batch_m0.json and .md.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import _wp
import epcjax
import peers
from _common import machine, write
from epcjax.solvers._linalg import auto_inverse
from throughput import lambdas, member_solve

LABEL = "epcjax rodas5p"


def runners(tol: float, linear_solver: str = "auto"):
    """(one, batch): the jitted plain solve of one parameter set and its vmap over a batch
    (`throughput.member_solve`)."""
    cfg = _wp.config(LABEL, tol)
    if linear_solver != "auto":
        cfg = epcjax.SolverConfig(solver=epcjax.Rodas5P(linear_solver=linear_solver), root_finder=cfg.root_finder,
                                  rtol=tol, atol=tol)  # fmt: skip
    one = member_solve("m0", cfg)
    return jax.jit(one), jax.jit(jax.vmap(one))


def inverse_cost(batch: int, inverse, n: int = 16, iters: int = 200, repeats: int = 5) -> float:
    """Median cost [us per lane and inverse] of ``inverse(W)`` on the batch's 16x16 matrices with
    M0's pattern (one per Rodas5P step and lane), ``iters`` of them in one jitted loop (as in the
    solver: no dispatch per call), on well-conditioned random matrices."""
    sp = epcjax.make_model("m0").jacobian_sparsity()
    P = sp.pattern | np.eye(n, dtype=bool)
    rng = np.random.default_rng(0)
    W = jnp.asarray(rng.normal(size=(batch, n, n)) * P + n * np.eye(n))
    inv = jax.vmap(inverse)

    @jax.jit
    def loop(W):
        # each iteration's matrix depends on the last inverse, so that none is hoisted or dropped
        return jax.lax.fori_loop(0, iters, lambda i, A: W + 1e-12 * inv(A), W)

    jax.block_until_ready(loop(W))
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(loop(W))
        walls.append(time.perf_counter() - t)
    return 1e6 * float(np.median(walls)) / (iters * batch)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--loop", type=int, default=16, help="parameter sets in the CVODES loops and the plain epcjax loop")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cvodes-tols", type=float, nargs="+", default=[1e-6, 1e-7, 1e-8],
                    help="CVODES loops timed (the first is the yardstick)")
    args = ap.parse_args(argv)
    if not 1 <= args.loop <= args.batch:
        raise SystemExit(f"batch_m0.py: error: --loop must be in 1..--batch ({args.batch}), got {args.loop}")
    mach = machine()
    cv_err = _wp.cvodes_error("m0", 1e-6)
    tol, ep_err = _wp.matched_tolerance("m0", LABEL, cv_err)
    print(f"CVODES error at 1e-6 {cv_err:.2e}; epcjax at {tol:g}: {ep_err:.2e}", flush=True)
    lams = lambdas(args.batch)
    lam_j = jnp.asarray(lams)
    cvs = {f"cvodes@{t:g}": peers.CasadiPeer("m0", rtol=t, atol=t, sens=peers.SENS_PARAMS) for t in args.cvodes_tols}
    base = f"cvodes@{args.cvodes_tols[0]:g}"
    one, batch = runners(tol)
    one_lapack, batch_lapack = runners(tol, "inverse")

    t = time.perf_counter()
    jax.block_until_ready(one(lam_j[0]))
    first_one = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(batch(lam_j))
    first_batch = time.perf_counter() - t
    jax.block_until_ready(one_lapack(lam_j[0]))
    jax.block_until_ready(batch_lapack(lam_j))
    for cv in cvs.values():
        cv.solve(lam=lams[0])

    walls = {k: [] for k in [*cvs, "epcjax_loop", "epcjax_batch", "epcjax_loop_lapack", "epcjax_batch_lapack"]}
    n = {k: args.loop for k in walls} | {"epcjax_batch": args.batch, "epcjax_batch_lapack": args.batch}
    cv_y, cv_steps = {}, {}
    for rnd in range(args.rounds):
        for k, cv in cvs.items():
            t = time.perf_counter()
            res = [cv.solve(lam=lam) for lam in lams[: args.loop]]
            walls[k].append(time.perf_counter() - t)
            cv_y[k], cv_steps[k] = [r.y for r in res], [r.nsteps for r in res]
        t = time.perf_counter()
        outs = [jax.block_until_ready(one(lam_j[i])) for i in range(args.loop)]
        walls["epcjax_loop"].append(time.perf_counter() - t)
        t = time.perf_counter()
        yb, codes, steps = jax.block_until_ready(batch(lam_j))
        walls["epcjax_batch"].append(time.perf_counter() - t)
        t = time.perf_counter()
        [jax.block_until_ready(one_lapack(lam_j[i])) for i in range(args.loop)]
        walls["epcjax_loop_lapack"].append(time.perf_counter() - t)
        t = time.perf_counter()
        ya, codes_a, steps_a = jax.block_until_ready(batch_lapack(lam_j))
        walls["epcjax_batch_lapack"].append(time.perf_counter() - t)
        print(f"round {rnd}: " + ", ".join(f"{k} {v[-1]:.2f} s" for k, v in walls.items()), flush=True)
    one_steps = [int(o[2]) for o in outs]

    rate = {k: [n[k] / w for w in v] for k, v in walls.items()}
    med = {k: float(np.median(v)) for k, v in rate.items()}
    ratio = {k: float(np.median([a / b for a, b in zip(rate[k], rate[base])])) for k in rate}
    steps, codes = np.asarray(steps), np.asarray(codes)
    # errors on the loop's sets against CVODES at 1e-9 (the benchmark's error measure): the batch's
    # lanes and the timed CVODES solves (whose accuracy differs from the nominal run's at the same rtol)
    tight = peers.CasadiPeer("m0", rtol=1e-9, atol=1e-9, sens=peers.SENS_PARAMS)
    refs = [tight.solve(lam=lam).y for lam in lams[: args.loop]]
    errs = {"epcjax_batch": [peers.error(np.asarray(yb[i]), refs[i], "m0") for i in range(args.loop)],
            "epcjax_batch_lapack": [peers.error(np.asarray(ya[i]), refs[i], "m0") for i in range(args.loop)]}
    errs |= {k: [peers.error(y, r, "m0") for y, r in zip(cv_y[k], refs)] for k in cvs}
    lane_error = {k: {"max": float(max(v)), "median": float(np.median(v))} for k, v in errs.items()}
    # the loosest CVODES loop at least as accurate as the batch's lanes (max over the sets)
    matched = next((k for k in cvs if lane_error[k]["max"] <= lane_error["epcjax_batch"]["max"]), None)
    ratio_matched = (float(np.median([a / b for a, b in zip(rate["epcjax_batch"], rate[matched])]))
                     if matched else None)  # fmt: skip
    wall_b = float(np.median(walls["epcjax_batch"]))
    wall_1 = float(np.median(walls["epcjax_loop"])) / args.loop
    cv_wall = float(np.median(walls[base])) / args.loop
    parts = {
        "epcjax_steps_mean": float(steps.mean()), "epcjax_steps_max": int(steps.max()),
        "epcjax_steps_min": int(steps.min()), "lockstep_factor": float(steps.max() / steps.mean()),
        "cvodes_steps_mean": {k: float(np.mean(v)) for k, v in cv_steps.items()},
        "us_per_step_alone": 1e6 * wall_1 / float(np.mean(one_steps)),
        # the batch's iterations run to its slowest lane: one iteration per step of that lane
        "us_per_lane_step_in_batch": 1e6 * wall_b / (int(steps.max()) * args.batch),
        "cvodes_us_per_step": 1e6 * cv_wall / float(np.mean(cv_steps[base])),
    }  # fmt: skip
    parts["batch_gain_per_lane_step"] = parts["us_per_step_alone"] / parts["us_per_lane_step_in_batch"]
    sp = epcjax.make_model("m0").jacobian_sparsity()
    parts["us_per_lane_inverse"] = inverse_cost(args.batch, lambda w: auto_inverse(w, sp))
    parts["us_per_lane_inverse_lapack"] = inverse_cost(args.batch, jnp.linalg.inv)
    # a batch in which every lane did only its own steps (no lockstep), at the batch's per-lane cost
    parts["ratio_bound_without_lockstep"] = ratio["epcjax_batch"] * parts["lockstep_factor"]
    # per-lane step cost that 10x the yardstick loop would need at today's step counts (with lockstep)
    parts["us_per_lane_step_for_10x"] = 1e6 / (10 * med[base] * int(steps.max()))
    payload = {"machine": mach, "scenario": "clutching", "perturbation": "+-10 % uniform on " + ", ".join(peers.SENS_PARAMS),
               "batch": args.batch, "loop": args.loop, "rounds": args.rounds, "tol": tol, "base": base,
               "nominal_error": ep_err, "cvodes_error_at_1e-6": cv_err,
               "first_call_s": {"epcjax_one": first_one, "epcjax_batch": first_batch},
               "walls": walls, "runs_per_s": med, "ratio_vs_cvodes": ratio,
               "failures": int(np.sum(codes != 0)) + int(np.sum(np.asarray(codes_a) != 0)),
               "arrow": {"batch_speedup": float(np.median([a / b for a, b in zip(rate["epcjax_batch"], rate["epcjax_batch_lapack"])])),
                         "loop_speedup": float(np.median([a / b for a, b in zip(rate["epcjax_loop"], rate["epcjax_loop_lapack"])])),
                         "same_steps": bool(np.array_equal(np.asarray(steps_a), steps)),
                         "max_scaled_diff": float(np.max(np.abs(np.asarray(ya) - np.asarray(yb)) / peers.SCALE["m0"]))},
               "lane_error": lane_error, "matched_cvodes": matched, "ratio_vs_matched_cvodes": ratio_matched,
               "parts": parts}  # fmt: skip
    p, le = parts, lane_error
    rows = [(f"CVODES loop (CasADi), rtol = atol {k.split('@')[1]}, {args.loop} solves", k) for k in cvs]
    rows += [(f"epcjax plain solve, loop of {args.loop}", "epcjax_loop"), (f"epcjax vmapped, batch {args.batch}", "epcjax_batch"),
             (f"epcjax plain solve, loop of {args.loop}, `linear_solver=\"inverse\"` (LAPACK)", "epcjax_loop_lapack"),
             (f"epcjax vmapped, batch {args.batch}, `linear_solver=\"inverse\"` (LAPACK)", "epcjax_batch_lapack")]
    lines = [
        f"Batch M0 against a CVODES loop ({args.rounds} rounds, each contender once per round; {mach['cpu']}, "
        f"{mach['cores']} cores (shared), load {mach['load_avg_1min']}, {mach['date']}). `python bench/batch_m0.py`", "",
        f"`clutching` on M0, six parameters +-10 % (1401 output points); epcjax Rodas5P at {tol:g}, the loosest "
        f"tolerance at which its nominal run (error {ep_err:.2e}) is as accurate as CVODES' at 1e-6 ({cv_err:.2e}). "
        f"Errors: on the loop's {args.loop} sets against CVODES at 1e-9 (scaled RMS, the largest over states). Ratios: "
        f"medians of the per-round ratios against the CVODES loop at {base.split('@')[1]} (the yardstick) and against "
        f"the loosest CVODES loop at least as accurate as the batch's lanes ({matched or 'none of those timed'}).", "",
        "| run | runs/s | error max / median | x CVODES 1e-6 |", "|---|---|---|---|",
        *[f"| {name} | {med[k]:.3g} | {le[k]['max']:.1e} / {le[k]['median']:.1e} | {ratio[k]:.2f} |"
          if k in le else f"| {name} | {med[k]:.3g} | (as the batch) | {ratio[k]:.2f} |" for name, k in rows], "",
        f"The default, whose W^-1 on M0 is the arrow inverse (block by block, in closed form), against LAPACK's dense "
        f"inverse (`Rodas5P(linear_solver=\"inverse\")`): "
        f"{payload['arrow']['batch_speedup']:.2f}x the batch's runs/s, {payload['arrow']['loop_speedup']:.2f}x the plain "
        f"solve's; the same step counts in every lane: {payload['arrow']['same_steps']}; largest scaled difference of "
        f"the trajectories {payload['arrow']['max_scaled_diff']:.1e}.", "",
        f"The batch against the CVODES loop as accurate as it: "
        + (f"{ratio_matched:.2f}x ({matched})." if matched else "no CVODES loop timed is as accurate."), "",
        f"Where the batch's time goes: epcjax takes {p['epcjax_steps_mean']:.0f} steps per lane on average "
        f"({p['epcjax_steps_min']}..{p['epcjax_steps_max']}), CVODES at {base.split('@')[1]} "
        f"{p['cvodes_steps_mean'][base]:.0f} per solve ({p['cvodes_us_per_step']:.1f} us each). One Rodas5P step "
        f"costs {p['us_per_step_alone']:.1f} us alone and {p['us_per_lane_step_in_batch']:.1f} us per lane inside the "
        f"batch ({p['batch_gain_per_lane_step']:.2f}x from vectorising); the lockstep factor (slowest lane / mean) is "
        f"{p['lockstep_factor']:.3f}, so a batch without lockstep would reach at most "
        f"{p['ratio_bound_without_lockstep']:.2f}x. Of a lane-step, the 16x16 inverse of W takes "
        f"{p['us_per_lane_inverse']:.1f} us (the default's arrow inverse; LAPACK's "
        f"{p['us_per_lane_inverse_lapack']:.1f} us; timed alone at this batch). 10x the loop at today's step counts "
        f"needs {p['us_per_lane_step_for_10x']:.1f} us per lane-step.", "",
        f"- vmapped M0 at {args.batch} lanes >= 10x a CVODES loop at {base.split('@')[1]}: "
        f"{'met' if ratio['epcjax_batch'] >= 10 else 'NOT met'} ({ratio['epcjax_batch']:.2f}x)",
    ]  # fmt: skip
    write("batch_m0", payload, "\n".join(lines) + "\n")
    return payload


if __name__ == "__main__":
    main()

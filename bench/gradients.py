"""Gradient cost: S(t) for six parameters (forward mode) and one reverse-mode gradient, in
absolute time and relative to a plain solve, against CasADi's CVODES forward sensitivities.

    python bench/gradients.py [--model m0] [--rounds 5]

Parameters `peers.SENS_PARAMS` (A_pst, V_d, m_pst, k_pst, mu_pst, alpha), `clutching`, 1401
output points. Two epcjax solvers, each at the tolerance matched to CVODES' state accuracy at
rtol 1e-6 (`_wp.matched_tolerance`):

* ``rodas5p`` (the default solver; its derivatives contain the derivative of its Jacobian);
* ``ros34pw2``, the W-method, whose Jacobian is held constant for AD (`epcjax.solvers._rosenbrock`):
  cheaper derivatives of the same accuracy, a slower plain solve (order 3).

For each: the plain solve (default adjoint); S(t) = d y(t) / d lambda on the whole grid by
``jax.jacfwd`` (``adjoint="forward"``); a reverse-mode gradient of a scalar (the RMS of p_ch and
x_pst over the grid, scaled) by ``jax.grad`` (default checkpointed adjoint: every step kept,
``SolverConfig.checkpoints=None``), and the same with equinox's default ``sqrt(2 max_steps)``
checkpoints (bounded memory; the backward pass recomputes steps). Accuracy: S(t1) against
CVODES at rtol 1e-10; the gradient against central differences of Rodas5P solves at rtol 1e-10
(h = 1e-4 lambda) and against forward mode (from S(t), same solver and tolerance) -- a gradient
that is not finite, is off by more than 5 % from the differences or differs from forward mode
by more than 1e-6 does not count as met.

CasADi (rtol 1e-6): plain solve, forward sensitivities of the final state (the issue's figure),
and of the whole trajectory. Round-robin timings, medians. Writes bench/results/gradients.json
and .md.
"""

from __future__ import annotations

import argparse
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import _wp
import epcjax
import peers
from _common import machine, write

SOLVERS = ("rodas5p", "ros34pw2")
SENS_WP_TOLS = (1e-5, 1e-6, 3e-7, 1e-7)
# equinox's default checkpoint count for max_steps = 100_000 (SolverConfig's default): sqrt(2 N)
BOUNDED_CHECKPOINTS = math.floor(-1.5 + math.sqrt(2 * epcjax.SolverConfig().max_steps + 0.25)) + 1


def _loss_columns(model):
    """The loss's state columns (p_ch, x_pst) and their scales."""
    cols = np.asarray([model.state_names.index("p_ch"), model.state_names.index("x_pst")])
    return cols, np.asarray(model.state_scale)[cols]


def epcjax_fns(model_name: str, solver: str):
    """Jitted plain solve, S(t) (jacfwd) and reverse gradient of one solver, each called as
    ``fn(lam, tol)`` (tolerances are leaves: one compilation serves every tolerance)."""
    model = epcjax.make_model(model_name)
    setup = epcjax.get_scenario("clutching").setup(model_name)
    lam0 = jnp.asarray([peers.NOMINAL[k] for k in peers.SENS_PARAMS])
    cols, sc = _loss_columns(model)

    def traj(lam, tol, adjoint, checkpoints=None):
        p = epcjax.params.replace(model.params, **dict(zip(peers.SENS_PARAMS, lam)))
        m = eqx.tree_at(lambda mm: mm.params, model, p)
        cfg = epcjax.SolverConfig(solver=solver, rtol=tol, atol=tol, adjoint=adjoint, checkpoints=checkpoints)
        return epcjax.solve(m, setup.inputs, setup.y0, setup.t1, n_save=peers.N_SAVE, config=cfg, throw=False).y

    def loss(lam, tol, checkpoints=None):
        y = traj(lam, tol, "recursive", checkpoints)
        return jnp.sqrt(jnp.mean((y[:, cols] / sc) ** 2))

    # XLA's default options, as epcjax.solve compiles its Rosenbrock fast path
    plain = jax.jit(lambda lam, tol: traj(lam, tol, "recursive"))
    sens = jax.jit(jax.jacfwd(lambda lam, tol: traj(lam, tol, "forward")))
    grad = jax.jit(jax.grad(loss))
    # bounded memory: equinox's default number of checkpoints, the backward pass recomputes steps
    grad_bounded = jax.jit(jax.grad(lambda lam, tol: loss(lam, tol, BOUNDED_CHECKPOINTS)))
    return lam0, plain, sens, grad, grad_bounded, jax.jit(loss)


def loss_gradient_from_S(y, S, model_name: str) -> np.ndarray:
    """d loss / d lambda from S(t) (forward mode): the reference the reverse gradient of the
    same discretisation must equal to rounding. loss = sqrt(mean(q^2)), q = y[:, cols] / scale."""
    cols, sc = _loss_columns(epcjax.make_model(model_name))
    q = np.asarray(y)[:, cols] / sc
    Sq = np.asarray(S)[:, cols, :] / sc[None, :, None]
    return np.mean(q[:, :, None] * Sq, axis=(0, 1)) / np.sqrt(np.mean(q**2))


def fd_gradient(loss, lam0, rel: float = 1e-4) -> np.ndarray:
    out = []
    for k in range(lam0.shape[0]):
        e = np.zeros(lam0.shape[0])
        e[k] = rel * float(lam0[k])
        out.append((float(loss(lam0 + e)) - float(loss(lam0 - e))) / (2 * e[k]))
    return np.asarray(out)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default="m0")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    model = args.model
    cv_err = _wp.cvodes_error(model, 1e-6)
    fns, first, tols, errs, compiled, S_t1, grads = {}, {}, {}, {}, {}, {}, {}
    g_fwd, grads_bounded = {}, {}
    g_fd = None
    for solver in SOLVERS:
        tol, err = _wp.matched_tolerance(model, f"epcjax {solver}", cv_err)
        tols[solver], errs[solver] = tol, err
        lam0, plain, sens, grad, grad_bounded, loss = compiled[solver] = epcjax_fns(model, solver)
        rows = {
            f"epcjax {solver} plain solve": lambda f=plain, tol=tol: f(lam0, tol).block_until_ready(),
            f"epcjax {solver} S(t), jacfwd, 6 params": lambda f=sens, tol=tol: f(lam0, tol).block_until_ready(),
            f"epcjax {solver} reverse gradient (jax.grad)": lambda f=grad, tol=tol: f(lam0, tol).block_until_ready(),
            f"epcjax {solver} reverse gradient, {BOUNDED_CHECKPOINTS} checkpoints": lambda f=grad_bounded, tol=tol: f(lam0, tol).block_until_ready(),
        }  # fmt: skip
        for k, f in rows.items():
            t = time.perf_counter()
            out = np.asarray(f())
            first[k] = time.perf_counter() - t
            print(f"{k} (rtol {tol:g}): first call {first[k]:.1f} s", flush=True)
            if "plain" in k:
                y_plain = out
            elif "S(t)" in k:
                S_t1[solver] = out[-1]
                g_fwd[solver] = loss_gradient_from_S(y_plain, out, model)
            elif "checkpoints" in k:
                grads_bounded[solver] = out
            elif "gradient" in k:
                grads[solver] = out
        fns.update(rows)
        if g_fd is None:  # central differences of the Rodas5P loss at rtol 1e-10
            g_fd = fd_gradient(lambda lam: loss(lam, 1e-10), lam0)
    # S(t) work-precision: the RMS error of S over the whole grid (normalised per state scale and
    # parameter value) against a Rodas5P jacfwd at rtol 1e-10, versus wall time, per tolerance
    # (the S(t) executables above: new tolerances do not recompile)
    norm = np.asarray(epcjax.make_model(model).state_scale)[None, :, None] / np.asarray(lam0)[None, None, :]
    S_ref = np.asarray(compiled[SOLVERS[0]][2](lam0, 1e-10))
    sens_wp = {}
    for solver in SOLVERS:
        sens_tol = compiled[solver][2]
        rows = []
        for tol in SENS_WP_TOLS:
            sens_tol(lam0, tol).block_until_ready()
            w = []
            for _ in range(2):
                t = time.perf_counter()
                S = np.asarray(sens_tol(lam0, tol))
                w.append(time.perf_counter() - t)
            err = float(np.sqrt(np.mean(((S - S_ref) / norm) ** 2)) / np.sqrt(np.mean((S_ref / norm) ** 2)))
            rows.append({"tol": tol, "s": min(w), "rel_rms_error": err})
            print(f"S(t) {solver} rtol {tol:g}: {min(w):.3f} s, error {err:.1e}", flush=True)
        sens_wp[solver] = rows
    cv = peers.CasadiPeer(model, rtol=1e-6, atol=1e-6, sens=peers.SENS_PARAMS)
    S_final_fn = cv.sensitivity_function("final")
    S_traj_fn = cv.sensitivity_function("trajectory")
    lam_np = np.asarray(lam0)
    fns.update({
        "casadi cvodes plain solve": lambda: cv.solve(lam=lam_np),
        "casadi cvodes forward sens, final state": lambda: S_final_fn(lam_np),
        "casadi cvodes forward sens, trajectory": lambda: S_traj_fn(lam_np),
    })  # fmt: skip
    res = _wp.interleaved(fns, rounds=args.rounds)
    cv0 = res["casadi cvodes plain solve"]["median_s"]
    fastest_plain = min(res[f"epcjax {s} plain solve"]["median_s"] for s in SOLVERS)
    for k, r in res.items():
        own = next((res[f"epcjax {s} plain solve"]["median_s"] for s in SOLVERS if k.startswith(f"epcjax {s} ")), cv0)
        r["x_own_plain_solve"] = r["median_s"] / own
        r["x_fastest_epcjax_plain_solve"] = r["median_s"] / fastest_plain if k.startswith("epcjax") else None
        r["first_call_s"] = first.get(k)
    # accuracy: S(t1) against a tight CVODES, the gradient against central differences
    S_cv = np.asarray(S_final_fn(lam_np)) * peers.SCALE[model][:, None]
    S_tight = np.asarray(peers.CasadiPeer(model, rtol=1e-10, atol=1e-10, sens=peers.SENS_PARAMS)
                         .sensitivity_function("final")(lam_np)) * peers.SCALE[model][:, None]  # fmt: skip
    sc = peers.SCALE[model][:, None] / lam_np[None, :]  # normalised: d(y/scale)/d(lam/lam0)

    def rel(a, b):
        return float(np.max(np.abs((a - b) / sc)) / np.max(np.abs(b / sc)))

    agreement = {f"epcjax_{s}_vs_cvodes_1e-10": rel(S_t1[s], S_tight) for s in SOLVERS}
    agreement["cvodes_1e-6_vs_cvodes_1e-10"] = rel(S_cv, S_tight)
    g_err = {s: float(np.max(np.abs((grads[s] - g_fd) * lam_np)) / np.max(np.abs(g_fd * lam_np)))
             if np.all(np.isfinite(grads[s])) else float("nan") for s in SOLVERS}  # fmt: skip
    # reverse against forward mode through the same discretisation: equal to rounding when the
    # backward pass replays the forward steps (the quantised step sizes of epcjax.solvers.StepControl)
    def rel_g(a, b):
        return float(np.max(np.abs((a - b) * lam_np)) / np.max(np.abs(b * lam_np)))

    rev_vs_fwd = {s: rel_g(grads[s], g_fwd[s]) for s in SOLVERS}
    rev_vs_fwd.update({f"{s}, {BOUNDED_CHECKPOINTS} checkpoints": rel_g(grads_bounded[s], g_fwd[s]) for s in SOLVERS})
    grad_ok = {s: bool(np.isfinite(g_err[s]) and g_err[s] < 0.05 and rev_vs_fwd[s] < 1e-6) for s in SOLVERS}
    # the targets compare a derivative with a plain solve of the same solver and tolerance: the
    # solver with the smallest such ratio is judged (both ratios are in the table and the summary)
    s_best = min(SOLVERS, key=lambda s: res[f"epcjax {s} S(t), jacfwd, 6 params"]["x_own_plain_solve"])
    g_best = min((s for s in SOLVERS if grad_ok[s]), key=lambda s: res[f"epcjax {s} reverse gradient (jax.grad)"]["x_own_plain_solve"],
                 default=None)  # fmt: skip
    s_row = res[f"epcjax {s_best} S(t), jacfwd, 6 params"]
    g_row = res[f"epcjax {g_best} reverse gradient (jax.grad)"] if g_best else None
    targets = {
        "S(t) faster than CVODES forward sensitivities (final state)": s_row["median_s"] < res["casadi cvodes forward sens, final state"]["median_s"],
        "S(t) <= 3x a plain solve (same solver and tolerance)": s_row["x_own_plain_solve"] <= 3.0,
        "reverse-mode gradient <= 4x a plain solve (same solver and tolerance)": bool(g_row and g_row["x_own_plain_solve"] <= 4.0),
    }  # fmt: skip
    payload = {"machine": machine(), "model": model, "params": list(peers.SENS_PARAMS), "epcjax_tol": tols,
               "epcjax_nominal_error": errs, "cvodes_error_at_1e-6": cv_err, "rounds": args.rounds, "timings": res,
               "sensitivity_agreement_at_t1": agreement, "gradient_vs_central_differences": g_err,
               "reverse_vs_forward_mode": rev_vs_fwd, "gradients_bounded_checkpoints": {s: grads_bounded[s].tolist() for s in SOLVERS},
               "gradient_fd": g_fd.tolist(), "gradients": {s: grads[s].tolist() for s in SOLVERS}, "sensitivity_work_precision": sens_wp,
               "targets": targets, "best_forward": f"epcjax {s_best} S(t), jacfwd, 6 params",
               "best_reverse": f"epcjax {g_best} reverse gradient (jax.grad)" if g_best else None}  # fmt: skip
    m = payload["machine"]
    tol_txt = ", ".join(f"{s} rtol {tols[s]:g} (error {errs[s]:.1e})" for s in SOLVERS)
    lines = [f"Gradients, {model.upper()} `clutching`, {len(peers.SENS_PARAMS)} parameters ({', '.join(peers.SENS_PARAMS)}); "
             f"epcjax {tol_txt}; CVODES at 1e-6 (error {cv_err:.1e}); round-robin, "
             f"{args.rounds} rounds, medians; {m['cpu']}, {m['cores']} cores (shared), load {m['load_avg_1min']}, {m['date']}.",
             "", "| run | median [s] | x own plain solve | x fastest epcjax plain solve | first call [s] |",
             "|---|---|---|---|---|"]  # fmt: skip
    for k, r in res.items():
        fc = f"{r['first_call_s']:.1f}" if r["first_call_s"] is not None else "-"
        xf = f"{r['x_fastest_epcjax_plain_solve']:.2f}" if r["x_fastest_epcjax_plain_solve"] is not None else "-"
        lines.append(f"| {k} | {r['median_s']:.3f} | {r['x_own_plain_solve']:.2f} | {xf} | {fc} |")
    lines += ["", "S(t1) agreement (max normalised difference / max) with CVODES at rtol 1e-10: "
              + ", ".join(f"{k.replace('_vs_cvodes_1e-10', '').replace('_', ' ')} {v:.1e}" for k, v in agreement.items()) + ".",
              "Reverse gradient against central differences (Rodas5P rtol 1e-10), max normalised error: "
              + ", ".join(f"{s} {g_err[s]:.1e}" for s in SOLVERS) + ".",
              "Reverse gradient against forward mode (from S(t), same solver and tolerance), max normalised difference: "
              + ", ".join(f"{s} {v:.1e}" for s, v in rev_vs_fwd.items()) + ".", ""]  # fmt: skip
    lines += [f"- {k}: {'met' if v else 'NOT met'}" for k, v in targets.items()] + [""]
    lines += ["S(t) work-precision (RMS error of S over the grid, normalised, against Rodas5P jacfwd at rtol 1e-10; "
              "best of 2 runs):", "", "| rtol | " + " | ".join(f"{s} time [s] | {s} error" for s in SOLVERS) + " |",
              "|---|" + "---|---|" * len(SOLVERS)]  # fmt: skip
    for i, tol in enumerate(SENS_WP_TOLS):
        lines.append(f"| {tol:g} | " + " | ".join(f"{sens_wp[s][i]['s']:.3f} | {sens_wp[s][i]['rel_rms_error']:.1e}" for s in SOLVERS) + " |")
    lines.append("")
    write("gradients", payload, "\n".join(lines) + "\n")
    return payload


if __name__ == "__main__":
    main()

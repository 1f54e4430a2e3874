"""Gradient cost: S(t) for six parameters (forward mode) and one reverse-mode gradient, in
absolute time and relative to a plain solve, against CasADi's CVODES forward sensitivities.

    python bench/gradients.py [--model m0] [--rounds 5]

Parameters `peers.SENS_PARAMS` (A_pst, V_d, m_pst, k_pst, mu_pst, alpha), `clutching`, 1401
output points. epcjax at the tolerance matched to CVODES' accuracy at rtol 1e-6
(`_wp.matched_tolerance`):

* plain solve (default adjoint);
* S(t) = d y(t) / d lambda on the whole grid: ``jax.jacfwd`` with ``adjoint="forward"``, and
  the same as six ``jax.jvp`` in a ``lax.map`` (sequential instead of vmapped tangents);
* a reverse-mode gradient of a scalar (the RMS of p_ch and x_pst over the grid, scaled):
  ``jax.grad`` with the default checkpointed adjoint.

CasADi (rtol 1e-6): plain solve, forward sensitivities of the final state (the issue's figure),
and of the whole trajectory. Round-robin timings, medians. The agreement of epcjax's S(t1) with
CVODES' (both at their working tolerance) and with a tight CVODES (rtol 1e-10) is reported.
Writes bench/results/gradients.json and .md.
"""

from __future__ import annotations

import argparse
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import _wp
import epcjax
import peers
from _common import machine, write
from epcjax.solve import _CPU_COMPILER_OPTIONS


def epcjax_fns(model_name: str, tol: float):
    model = epcjax.make_model(model_name)
    setup = epcjax.get_scenario("clutching").setup(model_name)
    lam0 = jnp.asarray([peers.NOMINAL[k] for k in peers.SENS_PARAMS])
    scale = jnp.asarray(model.state_scale)

    def traj(lam, adjoint):
        p = epcjax.params.replace(model.params, **dict(zip(peers.SENS_PARAMS, lam)))
        m = eqx.tree_at(lambda mm: mm.params, model, p)
        cfg = epcjax.SolverConfig(rtol=tol, atol=tol, adjoint=adjoint)
        return epcjax.solve(m, setup.inputs, setup.y0, setup.t1, n_save=peers.N_SAVE, config=cfg, throw=False).y

    cols = [model.state_names.index("p_ch"), model.state_names.index("x_pst")]

    def loss(lam):
        y = traj(lam, "recursive")
        return jnp.sqrt(jnp.mean((y[:, cols] / scale[jnp.asarray(cols)]) ** 2))

    def sens_map(lam):  # the same S(t), one jvp per parameter in sequence (lax.map) instead of vmapped
        f = lambda l: traj(l, "forward")  # noqa: E731
        tangents = jnp.eye(lam.shape[0], dtype=lam.dtype)
        return jnp.moveaxis(jax.lax.map(lambda e: jax.jvp(f, (lam,), (e,))[1], tangents), 0, -1)

    # outer jits with the compiler options epcjax.solve uses at the top level (half the compile)
    jit = functools.partial(jax.jit, compiler_options=_CPU_COMPILER_OPTIONS if jax.default_backend() == "cpu" else None)
    plain = jit(lambda lam: traj(lam, "recursive"))
    sens = jit(jax.jacfwd(lambda lam: traj(lam, "forward")))
    sens_seq = jit(lambda lam: sens_map(lam) * 1.0)
    grad = jit(jax.grad(loss))
    return lam0, {
        "epcjax plain solve": lambda: plain(lam0).block_until_ready(),
        "epcjax S(t), jacfwd, 6 params": lambda: sens(lam0).block_until_ready(),
        "epcjax S(t), 6 jvps in lax.map": lambda: sens_seq(lam0).block_until_ready(),
        "epcjax reverse gradient (jax.grad)": lambda: grad(lam0).block_until_ready(),
    }, sens_seq


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default="m0")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    model = args.model
    cv_err = _wp.cvodes_error(model, 1e-6)
    tol, err = _wp.matched_tolerance(model, "epcjax rodas5p", cv_err)
    lam0, fns, sens = epcjax_fns(model, tol)
    first = {}
    import time

    for k, f in fns.items():
        t = time.perf_counter()
        f()
        first[k] = time.perf_counter() - t
        print(f"{k}: first call {first[k]:.1f} s", flush=True)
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
    ep0 = res["epcjax plain solve"]["median_s"]
    cv0 = res["casadi cvodes plain solve"]["median_s"]
    for k, r in res.items():
        r["x_own_plain_solve"] = r["median_s"] / (ep0 if k.startswith("epcjax") else cv0)
        r["first_call_s"] = first.get(k)
    # agreement of the sensitivities at t1
    S_ep = np.asarray(sens(lam0))[-1] * 1.0  # (n, 6), SI
    S_cv = np.asarray(S_final_fn(lam_np)) * peers.SCALE[model][:, None]
    S_tight = np.asarray(peers.CasadiPeer(model, rtol=1e-10, atol=1e-10, sens=peers.SENS_PARAMS)
                         .sensitivity_function("final")(lam_np)) * peers.SCALE[model][:, None]  # fmt: skip
    sc = peers.SCALE[model][:, None] / lam_np[None, :]  # normalised: d(y/scale)/d(lam/lam0)

    def rel(a, b):
        return float(np.max(np.abs((a - b) / sc)) / np.max(np.abs(b / sc)))

    agreement = {"epcjax_vs_cvodes_1e-10": rel(S_ep, S_tight), "cvodes_1e-6_vs_cvodes_1e-10": rel(S_cv, S_tight)}
    best = min(("epcjax S(t), jacfwd, 6 params", "epcjax S(t), 6 jvps in lax.map"), key=lambda k: res[k]["median_s"])
    payload_best = best
    ep_s = res[best]["median_s"]
    targets = {
        "S(t) faster than CVODES forward sensitivities (final state)": ep_s < res["casadi cvodes forward sens, final state"]["median_s"],
        "S(t) <= 3x a plain solve": res[best]["x_own_plain_solve"] <= 3.0,
        "reverse-mode gradient <= 4x a plain solve": res["epcjax reverse gradient (jax.grad)"]["x_own_plain_solve"] <= 4.0,
    }  # fmt: skip
    payload = {"machine": machine(), "model": model, "params": list(peers.SENS_PARAMS), "epcjax_tol": tol,
               "epcjax_nominal_error": err, "cvodes_error_at_1e-6": cv_err, "rounds": args.rounds, "timings": res,
               "sensitivity_agreement_at_t1": agreement, "targets": targets, "best_forward": payload_best}  # fmt: skip
    m = payload["machine"]
    lines = [f"Gradients, {model.upper()} `clutching`, {len(peers.SENS_PARAMS)} parameters ({', '.join(peers.SENS_PARAMS)}); "
             f"epcjax Rodas5P at rtol {tol:g} (error {err:.1e}), CVODES at 1e-6 (error {cv_err:.1e}); round-robin, "
             f"{args.rounds} rounds, medians; {m['cpu']}, {m['cores']} cores (shared), load {m['load_avg_1min']}, {m['date']}.",
             "", "| run | median [s] | x own plain solve | first call [s] |", "|---|---|---|---|"]  # fmt: skip
    for k, r in res.items():
        fc = f"{r['first_call_s']:.1f}" if r["first_call_s"] is not None else "-"
        lines.append(f"| {k} | {r['median_s']:.3f} | {r['x_own_plain_solve']:.2f} | {fc} |")
    lines += ["", f"S(t1) agreement (max normalised difference / max): epcjax vs CVODES 1e-10 "
              f"{agreement['epcjax_vs_cvodes_1e-10']:.1e}; CVODES 1e-6 vs 1e-10 {agreement['cvodes_1e-6_vs_cvodes_1e-10']:.1e}.",
              ""] + [f"- {k}: {'met' if v else 'NOT met'}" for k, v in targets.items()] + [""]  # fmt: skip
    write("gradients", payload, "\n".join(lines) + "\n")
    return payload


if __name__ == "__main__":
    main()

"""Work-precision diagrams: error against an rtol 1e-11 reference versus wall time.

    python bench/work_precision.py [--models m2 m1 m0] [--budget 20]

For each model and the `clutching` scenario (1.4 s, 1401 output points), tolerances
rtol = atol = 1e-3 .. 1e-9 (atol in units of each state's scale, epcjax's convention; the peers
integrate the same scaled states), for epcjax's solver configurations and the peers of
`bench/peers.py`. Error: the largest over the states of the RMS over the output grid of
(y - y_ref) / scale, y_ref = CasADi CVODES at rtol = atol = 1e-11 (`_wp.reference`); also the
thesis' L2 index (3.3) of p_ch and x_pst in %. A method stops at the first tolerance whose run
takes longer than ``--budget`` seconds (the tighter ones are reported as skipped).

Then the head-to-head at matched accuracy, measured round-robin in this process: CVODES at
rtol 1e-6 (the issue's peer set-up), scipy's best (LSODA, rtol 1e-6) and diffrax Kvaerno5 +
Newton (rtol 1e-6, the old default) against epcjax's Rodas5P (and Tsit5 on M2) at the loosest
tolerance of a finer grid (1, 2, 5 per decade) whose error is no larger than CVODES' at 1e-6.

Also: the agreement of the peer models with epcjax (CVODES at 1e-11 against epcjax Rodas5P at
rtol 1e-10). Writes bench/results/work_precision.json, .md and work_precision_<model>.png.
"""

from __future__ import annotations

import argparse

import numpy as np

import _wp
import peers
from _common import RESULTS, machine, write


def _l2(y, ref, model):
    t = peers.output_grid()
    cols = {"m0": (13, 15), "m1": (0, 2), "m2": (0, 2)}[model]
    e = peers.l2_percent(t, y[:, list(cols)], ref[:, list(cols)])
    return {"p_ch": float(e[0]), "x_pst": float(e[1])}


def sweep(model: str, methods, budget: float, tols=_wp.TOLS) -> dict:
    ref = _wp.reference(model)
    out = {}
    for label in methods:
        pts = []
        skipped = False
        for tol in tols:
            if skipped:
                pts.append(dict(tol=tol, skipped=f"a looser tolerance took > {budget} s"))
                continue
            try:
                m = _wp.measure(_wp.runner(model, label, tol), budget_s=budget)
            except Exception as e:  # a failed solve is a result too
                pts.append(dict(tol=tol, failed=str(e).splitlines()[0][:200]))
                print(f"{model} {label} {tol:g}: FAILED {str(e)[:120]}", flush=True)
                continue
            y, steps, extra = m.pop("out")
            err = peers.error(y, ref, model)
            pt = dict(tol=tol, error=err, l2_percent=_l2(y, ref, model), steps=steps, **m)
            if label.startswith("scipy"):
                pt["nfev"] = extra
            elif label in _wp.CONFIGS:
                pt["rejected"] = extra
            pts.append(pt)
            print(f"{model} {label} {tol:g}: {m['median_s']:.4f} s (first {m['first_s']:.2f} s), steps {steps}, "
                  f"error {err:.2e}", flush=True)  # fmt: skip
            if m["median_s"] > budget:
                skipped = True
        out[label] = pts
    return out


def matched(points, target_error):
    """The loosest tolerance whose measured error is <= target_error (None if none)."""
    ok = [p for p in points if "error" in p and p["error"] <= target_error]
    return max(ok, key=lambda p: p["tol"]) if ok else None


def head_to_head(model: str, rounds: int) -> dict:
    """Round-robin timings at matched accuracy: epcjax at the loosest tolerance (of the finer
    `_wp.MATCH_CANDIDATES`) whose error is <= CVODES' at rtol 1e-6, against the peers at 1e-6."""
    cv_err = _wp.cvodes_error(model, 1e-6)
    labels = ["epcjax rodas5p"] + (["diffrax tsit5"] if model == "m2" else [])
    fns, tols = {}, {}
    for label in labels:
        tol, _ = _wp.matched_tolerance(model, label, cv_err)
        tols[label] = tol
        fns[f"{label} @{tol:g}"] = _wp.runner(model, label, tol)
    fns["casadi cvodes @1e-6"] = _wp.runner(model, "casadi cvodes", 1e-6)
    fns["scipy LSODA @1e-6"] = _wp.runner(model, "scipy LSODA", 1e-6)
    fns["diffrax kvaerno5+newton @1e-6"] = _wp.runner(model, "diffrax kvaerno5+newton", 1e-6)
    res = _wp.interleaved(fns, rounds=rounds)
    ref = _wp.reference(model)
    for k, f in fns.items():
        y, steps, _ = f()
        res[k]["error"] = peers.error(y, ref, model)
        res[k]["steps"] = steps
    ep_key = min((k for k in res if k.startswith(("epcjax", "diffrax tsit5"))), key=lambda k: res[k]["median_s"])
    ep = res[ep_key]["median_s"]
    for k in res:
        res[k]["ratio_to_epcjax"] = res[k]["median_s"] / ep
    return {"cvodes_error_at_1e-6": cv_err, "epcjax_tols": tols, "fastest_epcjax": ep_key, "rounds": rounds,
            "timings": res}  # fmt: skip


def agreement(model: str) -> dict:
    import epcjax

    tr = epcjax.simulate(epcjax.make_model(model), "clutching", n_save=peers.N_SAVE,
                         config=epcjax.SolverConfig(solver="rodas5p", rtol=1e-10, atol=1e-10))  # fmt: skip
    ref = _wp.reference(model)
    y = np.asarray(tr.y)
    return {"error_vs_cvodes_1e-11": peers.error(y, ref, model), "l2_percent": _l2(y, ref, model)}


def plot(model: str, wp: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    for label, pts in wp.items():
        ok = [p for p in pts if "error" in p]
        if not ok:
            continue
        style = "-o" if label.startswith("epcjax") else "--s" if label.startswith("diffrax") else ":^"
        ax.loglog([p["median_s"] for p in ok], [max(p["error"], 1e-14) for p in ok], style, label=label, ms=4)
    ax.set_xlabel("wall time per solve [s] (median)")
    ax.set_ylabel("error: max over states of RMS (y - y_ref)/scale")
    tols = sorted({p["tol"] for pts in wp.values() for p in pts})
    ax.set_title(f"{model.upper()} clutching, rtol = atol = {max(tols):g} .. {min(tols):g}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--models", nargs="+", default=["m2", "m1", "m0"])
    ap.add_argument("--budget", type=float, default=20.0, help="seconds per run before tighter tolerances are skipped")
    ap.add_argument("--rounds", type=int, default=7, help="rounds of the head-to-head")
    ap.add_argument("--m0-tols", nargs="+", type=float, default=None,
                    help="a reduced tolerance grid for M0 (its runs are the slow ones)")
    ap.add_argument("--m0-methods", nargs="+", default=None, help="a subset of the M0 methods (labels)")
    args = ap.parse_args(argv)
    payload = {"machine": machine(), "scenario": "clutching", "n_save": peers.N_SAVE, "tols": list(_wp.TOLS),
               "reference": f"casadi cvodes rtol = atol = {_wp.REF_TOL}", "models": {}}  # fmt: skip
    lines = ["Work precision, `clutching`; error = max over states of RMS((y - y_ref)/scale), y_ref = CVODES at "
             f"1e-11; {payload['machine']['cpu']}, {payload['machine']['cores']} cores (shared), load "
             f"{payload['machine']['load_avg_1min']}, {payload['machine']['date']}.", ""]  # fmt: skip
    for model in args.models:
        methods = _wp.EPCJAX_METHODS[model] + _wp.PEER_METHODS
        tols = _wp.TOLS
        if model == "m0" and args.m0_methods:
            methods = tuple(m for m in methods if m in args.m0_methods)
        if model == "m0" and args.m0_tols:
            tols = tuple(args.m0_tols)
            payload["m0_tols"] = list(tols)
        wp = sweep(model, methods, args.budget, tols)
        entry = {"points": wp, "agreement": agreement(model), "head_to_head": head_to_head(model, args.rounds)}
        payload["models"][model] = entry
        plot(model, wp, RESULTS / f"work_precision_{model}.png")
        lines += [f"### {model.upper()}", "", "| method | " + " | ".join(f"{t:g}" for t in tols) + " |",
                  "|---|" + "---|" * len(tols)]  # fmt: skip
        if tuple(tols) != tuple(_wp.TOLS):
            lines[-2:-2] = [f"(reduced tolerance grid for time: {', '.join(f'{t:g}' for t in tols)}; "
                            f"methods: {', '.join(methods)})", ""]
        for label, pts in wp.items():
            cells = []
            for p in pts:
                if "error" in p:
                    cells.append(f"{p['median_s']:.3g} s / {p['error']:.1e} / {p['steps']}")
                else:
                    cells.append("skipped" if "skipped" in p else "failed")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines += ["", "(cells: median wall / error / steps; scipy reports no step count: -1)", ""]
        h = entry["head_to_head"]
        if "timings" in h:
            lines += [f"Head-to-head at matched accuracy (round-robin, {h['rounds']} rounds, medians): CVODES error "
                      f"at rtol 1e-6 = {h['cvodes_error_at_1e-6']:.2e}; epcjax at the loosest tolerance with an error "
                      "no larger.", "",
                      "| run | median [s] | min [s] | error | time / epcjax |", "|---|---|---|---|---|"]  # fmt: skip
            for k, r in h["timings"].items():
                lines.append(f"| {k} | {r['median_s']:.4f} | {r['min_s']:.4f} | {r['error']:.2e} | {r['ratio_to_epcjax']:.2f} |")
        a = entry["agreement"]
        lines += ["", f"Peer model agreement: epcjax Rodas5P (rtol 1e-10) vs CVODES (1e-11): error "
                  f"{a['error_vs_cvodes_1e-11']:.1e}, L2 p_ch {a['l2_percent']['p_ch']:.1e} %, x_pst "
                  f"{a['l2_percent']['x_pst']:.1e} %.", ""]  # fmt: skip
    write("work_precision", payload, "\n".join(lines) + "\n")
    return payload


if __name__ == "__main__":
    main()

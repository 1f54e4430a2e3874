"""``epcjax stability``: the equilibria of M2 over (V_d, x), Fig. 4.1, and the pitchfork question."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import UsageError, check_output_dir, int_at_least, positive_float, staged_output


def register(sub) -> None:
    p = sub.add_parser(
        "stability",
        help="Equilibria of M2 over dead volume and stroke classified by (4.25) and eigenvalues (Fig. 4.1); "
        "counts the equilibria per closed-valve trajectory (Section 6.3).",
        description="Writes OUT/equilibria.npz (axes V_d, x_pst: p_ch, criterion (4.25), classes, eigenvalues, "
        "residuals), OUT/fig4_1.png, OUT/pitchfork.npz, OUT/pitchfork.png and OUT/stability.json (counts, "
        "critical dead volume, cusp, fold windows, closed-valve simulations and the answer).",
    )
    p.add_argument("--vd-min", type=positive_float, default=1e-4, help="smallest dead volume [m^3] (default 1e-4)")
    p.add_argument("--vd-max", type=positive_float, default=4e-3, help="largest dead volume [m^3] (default 4e-3, as Fig. 4.1)")
    p.add_argument("--n-vd", type=int_at_least(2), default=40, help="dead volumes (default 40)")
    p.add_argument("--x-max", type=positive_float, default=0.02, help="largest stroke [m] (default 0.02)")
    p.add_argument("--n-x", type=int_at_least(2), default=161, help="strokes (default 161)")
    p.add_argument("--n-mass", type=int_at_least(2), default=81, help="gas masses per dead volume in the count (default 81)")
    p.add_argument("--characteristic", choices=("cubic", "pchip"), default="cubic",
                   help="Fl2 of M2: MODEL.md's cubic (default) or M0's PCHIP table")  # fmt: skip
    p.add_argument("--no-sim", action="store_true", help="skip the closed-valve M2 simulations")
    p.add_argument("--out", default="epcjax-out/stability", help="output directory (default epcjax-out/stability)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _simulate(model, V_d: float, progress: bool) -> list[dict]:
    """Closed valves from p slightly off the unstable middle equilibrium, same gas mass."""
    import numpy as np

    from ..analysis import stability as stab
    from ..inputs import MassFlowSchedule
    from ..solvers import solve

    m = stab.with_dead_volume(model, V_d)
    folds = stab.fold_points(m)
    if folds.size != 2:
        return []
    mg = 0.5 * sum(float(stab.gas_mass_on_curve(m, f)) for f in folds)
    eq = stab.equilibria_at_mass(m, mg)
    if eq["x"].size != 3:
        return []
    x_mid = float(eq["x"][1])
    pr = m.params
    sims = []
    for sign, label in ((+1, "x* + 0.1 mm"), (-1, "x* - 0.1 mm")):
        x0 = x_mid + sign * 1e-4
        p0 = mg * float(pr.constants.R * pr.disturbances.T_amb) / float(pr.chamber.V_d + pr.piston.A_pst * x0)
        tr = solve(m, MassFlowSchedule.constant(0.0), np.asarray([p0, 0.0, x0]), 1.5, n_save=601, progress=progress)
        pv = np.asarray(tr.y[:, 0]) * (float(pr.chamber.V_d) + float(pr.piston.A_pst) * np.asarray(tr.y[:, 2]))
        sims.append({"label": f"start {label}", "t": np.asarray(tr.t), "x_pst": np.asarray(tr.y[:, 2]),
                     "p_ch": np.asarray(tr.y[:, 0]), "x_end": float(tr.y[-1, 2]), "x_eq": [float(v) for v in eq["x"]],
                     "mass_drift": float(np.max(np.abs(pv / pv[0] - 1.0)))})  # fmt: skip
    return sims


def run(args: argparse.Namespace) -> int:
    if not args.vd_min < args.vd_max:
        raise UsageError(f"argument --vd-max: must be > --vd-min {args.vd_min:g}, got {args.vd_max:g}")
    out = check_output_dir(args.out)
    with staged_output(out) as stage:
        written = _run(args, stage)
    print("wrote " + ", ".join(str(out / p.relative_to(stage)) for p in written))
    return 0


def _run(args, out: Path) -> list[Path]:
    import equinox as eqx
    import numpy as np

    from .. import make_model
    from ..analysis import stability as stab
    from ..characteristic import PchipTable
    from ..io import write_json

    model = make_model("m2")
    if args.characteristic == "pchip":
        model = eqx.tree_at(lambda m: m.params.load, model, PchipTable.default())
    V_d = np.linspace(args.vd_min, args.vd_max, args.n_vd)
    x = np.linspace(0.0, args.x_max, args.n_x)
    print(f"M2 ({args.characteristic} Fl2): equilibria on {args.n_vd} x {args.n_x} (V_d, x) points")
    emap = stab.equilibrium_map(model, V_d, x)
    written = emap.save(out)
    written.append(stab.figure_4_1(emap, out / "fig4_1.png", title=f"M2 equilibria, {args.characteristic} Fl2 (cf. Fig. 4.1)"))
    cp = stab.cusp(model)
    V_rows = sorted(set(np.round(np.linspace(max(args.vd_min, 5e-4), args.vd_max, 8), 6)) | {round(cp["V_d_c"] * 1.05, 6)})
    study = stab.pitchfork_study(model, V_rows, (0.0, args.x_max), n_mass=args.n_mass, progress=not args.no_progress)
    sims = [] if args.no_sim else _simulate(model, 3e-3, progress=not args.no_progress)
    curves = [5.5982e-4, cp["V_d_c"], 3e-3, args.vd_max]
    written.append(stab.pitchfork_figure(model, study, out / "pitchfork.png", curves, sims))
    np.savez(out / "pitchfork.npz", **{f"{k}_{i}": np.asarray(v) for i, r in enumerate(study["rows"]) for k, v in r.items()})
    written.append(out / "pitchfork.npz")
    rows = []
    for r in study["rows"]:
        rows.append({"V_d": r["V_d"], "max_equilibria_per_trajectory": int(r["count"].max()),
                     "n_masses": int(r["count"].size), "n_masses_with_3": int(np.sum(r["count"] == 3)),
                     "fold_x": r["folds_x"].tolist(), "fold_window_m_gas": r["fold_m_gas"].tolist(),
                     "fold_window_rel_width": float(np.ptp(r["fold_m_gas"]) / np.mean(r["fold_m_gas"])) if r["fold_m_gas"].size == 2 else 0.0,
                     "max_residual": r["max_residual"]})  # fmt: skip
    nominal = stab.classify(model, [6.071e-3])
    answer = (
        "Along a trajectory with closed valves the gas mass m = pV/(R T_amb) is conserved, and the equilibria on it "
        "are the roots of G(x) = p*(x) V(x)/(R T_amb) - m with G' proportional to (4.25). Where (4.25) holds for all "
        "x (V_d below the cusp value V_d,c = {vc:.4g} m^3 with this Fl2) each trajectory has exactly one equilibrium. "
        "Above V_d,c, (4.25) fails on a band of strokes and a trajectory has three equilibria (stable, unstable, "
        "stable) exactly when its gas mass lies in the window between the two fold values, one otherwise. The two "
        "ends of the window are saddle-node (fold) bifurcations, which meet in a cusp at (V_d,c, x_c = {xc:.4g} m). "
        "So the conjectured 'three instead of one' is right, but generically it is a fold pair / cusp, not a "
        "pitchfork: M2 has no symmetry, and a pitchfork appears only on the one path through the cusp point."
    ).format(vc=cp["V_d_c"], xc=cp["x_c"])
    summary = {"characteristic": args.characteristic, "grid": {"V_d": [args.vd_min, args.vd_max, args.n_vd],
               "x_pst": [0.0, args.x_max, args.n_x]}, "counts": emap.counts(),
               "critical_dead_volume_on_grid": emap.critical_dead_volume(), "classes_agree_425_vs_eig": bool(np.all(emap.cls == emap.cls_eig)),
               "max_residual": float(np.max(emap.residual)), "cusp": cp,
               "nominal_x_star": {"x": 6.071e-3, "p": float(nominal["p"][0]), "class": stab.CLASS_NAMES[int(nominal["cls"][0])],
                                  "criterion_425": float(nominal["criterion"][0]),
                                  "eigenvalues": [[float(e.real), float(e.imag)] for e in nominal["eigvals"][0]]},
               "per_dead_volume": rows,
               "closed_valve_simulations": [{k: v for k, v in s.items() if k not in ("t", "x_pst", "p_ch")} for s in sims],
               "answer_section_6_3": answer}  # fmt: skip
    written.append(write_json(out / "stability.json", summary))
    md = [f"# M2 equilibria ({args.characteristic} Fl2), cf. Fig. 4.1 and Section 6.3", "",
          f"Grid: {args.n_vd} dead volumes {args.vd_min:g}..{args.vd_max:g} m^3 x {args.n_x} strokes 0..{args.x_max:g} m. "
          f"Classes: {emap.counts()}; (4.25) and eigenvalues agree: {summary['classes_agree_425_vs_eig']}; "
          f"max residual {summary['max_residual']:.2g} (1/s, scaled).", "",
          f"Nominal x* = 6.071 mm: p* = {summary['nominal_x_star']['p']:.1f} Pa, (4.25) = "
          f"{summary['nominal_x_star']['criterion_425']:.4g} N/m, {summary['nominal_x_star']['class']}.", "",
          f"Cusp: V_d,c = {cp['V_d_c']:.5g} m^3, x_c = {cp['x_c'] * 1e3:.3f} mm.", "",
          "| V_d [m^3] | max equilibria per trajectory | masses with 3 / sampled | fold strokes [mm] | fold window rel. width |",
          "|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        md.append(f"| {r['V_d']:.4g} | {r['max_equilibria_per_trajectory']} | {r['n_masses_with_3']} / {r['n_masses']} | "
                  f"{', '.join(f'{v * 1e3:.2f}' for v in r['fold_x']) or '-'} | {r['fold_window_rel_width']:.3g} |")  # fmt: skip
    md += [""] + [f"* closed valves, {s['label']}: x -> {s['x_end'] * 1e3:.3f} mm (equilibria "
                  f"{[round(v * 1e3, 3) for v in s['x_eq']]} mm, gas-mass drift {s['mass_drift']:.1g})" for s in sims]
    md += ["", answer, ""]
    (out / "stability.md").write_text("\n".join(md))
    written.append(out / "stability.md")
    print(f"classes: {emap.counts()}; unstable from V_d = {emap.critical_dead_volume():.4g} m^3 on the grid; "
          f"cusp V_d,c = {cp['V_d_c']:.5g} m^3 at x_c = {cp['x_c'] * 1e3:.3f} mm")  # fmt: skip
    for r in rows:
        print(f"  V_d = {r['V_d']:.4g}: up to {r['max_equilibria_per_trajectory']} equilibria per trajectory; "
              f"fold window rel. width {r['fold_window_rel_width']:.3g}")  # fmt: skip
    for s in sims:
        print(f"  closed valves, {s['label']}: x -> {s['x_end'] * 1e3:.3f} mm (equilibria {[round(v * 1e3, 3) for v in s['x_eq']]} mm)")
    print(answer)
    return written

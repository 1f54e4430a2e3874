"""``epcjax identify``: fit M0's unknown parameters to synthetic measurements; fit M1/M2 to M0."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import check_output_dir, int_at_least, positive_float, staged_output, user_input
from .sensitivity import add_solver_args, config_from
from .simulate import THESIS_DEVIATION

THESIS_FIG_3_7 = {m: THESIS_DEVIATION[m] for m in ("m1", "m2")}  # Fig. 3.7 vs the bench measurement [%]

SIMPLIFY = {"m1": ("alpha", "k_pst", "mu_pst", "V_d"), "m2": ("alpha", "k_pst", "V_d", "Fl_scale")}


def register(sub) -> None:
    p = sub.add_parser(
        "identify",
        help="Identify M0's unknown (Table A.1 'UK') parameters from synthetic noisy measurements, and fit "
        "M1/M2 to M0 (model simplification); optax L-BFGS, Gauss-Newton uncertainty, L2 indices.",
        description="--task m0: a 'measured' data set from M0 with perturbed true values of the UK parameters, "
        "the outputs (2.69) and Table 2.7 noise; an identifiability screen of all nine UK parameters; a fit of "
        "the identifiable ones. Writes OUT/identify_m0.{json,npz,png}. --task simplify: M1's "
        f"{','.join(SIMPLIFY['m1'])} and M2's {','.join(SIMPLIFY['m2'])} fitted to M0's clutching run, "
        "minimising eps_p^2 + eps_x^2 (3.3); writes OUT/simplify.{json,png}.",
    )
    p.add_argument("--task", choices=("m0", "simplify", "all"), default="all", help="what to fit (default all)")
    p.add_argument("--t1", type=positive_float, default=0.2, help="horizon of the M0 identification sequence [s] (default 0.2)")
    p.add_argument("--n-save", type=int_at_least(2), default=401, help="samples of the M0 data set (default 401)")
    p.add_argument("--no-noise", action="store_true", help="noise-free synthetic data")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--max-iter", type=int_at_least(1), default=30, help="optimiser iterations per fit (default 30)")
    add_solver_args(p)
    p.add_argument("--out", default="epcjax-out/identify", help="output directory (default epcjax-out/identify)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _outputs_figure(t, data, y0, yfit, names, path):
    from ..plots import pyplot

    plt = pyplot()
    rows = [("currents [A]", [n for n in names if n.startswith("i_")], 1.0), ("p_ch [bar]", ["p_ch"], 1e-5),
            ("x_pst [mm]", ["x_pst"], 1e3)]  # fmt: skip
    fig, axes = plt.subplots(len(rows), 1, figsize=(8, 7.5), sharex=True)
    for ax, (label, cols, k) in zip(axes, rows):
        for c in cols:
            j = names.index(c)
            ax.plot(t, data[:, j] * k, ".", ms=1.5, color="0.6")
            ax.plot(t, y0[:, j] * k, "--", lw=1.0)
            ax.plot(t, yfit[:, j] * k, "-", lw=1.2, label=c)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=4)
    axes[0].set_title("M0 identification: measured (dots), start (dashed), fitted (solid)")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def _task_m0(args, out: Path) -> list[Path]:
    import jax.numpy as jnp
    import numpy as np

    from ..analysis import identify as idf
    from .. import make_model
    from ..io import write_json

    config = config_from(args)
    model = make_model("m0")
    problem = idf.identification_problem(model, idf.UNKNOWN, t1=args.t1, n_save=args.n_save)
    nominal = dict(zip(problem.names, np.asarray(problem.nominal).tolist()))
    truth = {n: nominal[n] * idf.DEFAULT_TRUTH_FACTORS.get(n, 1.0) for n in problem.names}
    print(f"M0: synthetic data, {args.n_save} samples on [0, {args.t1}] s, noise {'off' if args.no_noise else 'Table 2.7'}; "
          f"true values {', '.join(f'{k}={v:.5g}' for k, v in truth.items())} (compiling the forward-mode solve)")  # fmt: skip
    data = idf.synthetic_dataset(problem, truth, noise=not args.no_noise, seed=args.seed, config=config)
    residual = idf.MeasurementResidual(jnp.asarray(data.y), jnp.asarray(data.sigma))
    r0, J0, _ = idf.residual_and_jacobian(problem, residual, problem.nominal, config)
    screen = idf.identifiability(J0 * np.asarray(problem.nominal)[None, :], problem.names, rel_std_max=0.5)
    print(f"identifiable at the start (rel. std <= 50 %): {screen['free']}; held fixed: {screen['fixed']}")
    res = idf.fit(problem, residual, free=screen["free"], truth=truth, config=config, max_iter=args.max_iter,
                  progress=not args.no_progress)  # fmt: skip
    y0 = idf.simulate_outputs(problem, problem.nominal, config)
    yfit = idf.simulate_outputs(problem, res.lam_fit, config)
    before = idf.l2_indices(data.t, data.y, y0, data.names)
    after = idf.l2_indices(data.t, data.y, yfit, data.names)
    after_clean = idf.l2_indices(data.t, data.y_clean, yfit, data.names)
    before_clean = idf.l2_indices(data.t, data.y_clean, y0, data.names)
    noise_floor = idf.l2_indices(data.t, data.y_clean, data.y, data.names)
    summary = {"task": "m0", "t1": args.t1, "n_save": args.n_save, "noise": not args.no_noise, "seed": args.seed,
               "solver": args.solver, "rtol": float(config.rtol), "sigma": dict(zip(data.names, data.sigma.tolist())),
               "screen": {"free": screen["free"], "fixed": screen["fixed"],
                          "rel_std_at_start": dict(zip(problem.names, screen["rel_std"].tolist())),
                          "column_norm": dict(zip(problem.names, screen["column_norm"].tolist()))},
               "fit": res.as_dict(), "l2_before_vs_measured": before, "l2_after_vs_measured": after,
               "l2_before_vs_noise_free": before_clean, "l2_after_vs_noise_free": after_clean, "l2_noise_floor": noise_floor}  # fmt: skip
    written = [write_json(out / "identify_m0.json", summary)]
    np.savez(out / "identify_m0.npz", t=data.t, y_measured=data.y, y_clean=data.y_clean, y_start=y0, y_fit=yfit,
             output_names=np.asarray(data.names), sigma=data.sigma)  # fmt: skip
    written.append(out / "identify_m0.npz")
    written.append(_outputs_figure(data.t, data.y, y0, yfit, list(data.names), out / "identify_m0.png"))
    md = ["# M0 identification from synthetic measurements", "",
          f"Data: outputs (2.69), {args.n_save} samples on [0, {args.t1}] s, noise {'off' if args.no_noise else 'Table 2.7'} "
          f"(seed {args.seed}); {args.solver} rtol {float(config.rtol):g}. Held fixed by the identifiability screen: "
          f"{', '.join(screen['fixed']) or '-'}.", "",
          "| parameter | true | start | fitted | error | GN std |", "|---|---|---|---|---|---|"]  # fmt: skip
    for row in res.table():
        if row["free"]:
            md.append(f"| {row['name']} | {row['true']:.5g} | {row['init']:.5g} | {row['fit']:.5g} | "
                      f"{row['rel_error']:+.2%} | {row['rel_std']:.2%} |")  # fmt: skip
    md += ["", f"Reduced chi^2 {res.reduced_chi2:.3f}; {len(res.loss_history) - 2} iterations, {res.n_evaluations} "
           f"evaluations, {res.wall_s:.1f} s.", "",
           "| L2 partial error (2.77) [%] | start | fitted |", "|---|---|---|",
           f"| vs measurement | {before['partial']:.2f} | {after['partial']:.2f} |",
           f"| vs noise-free outputs | {before_clean['partial']:.2f} | {after_clean['partial']:.2f} |",
           f"| noise floor (noise-free vs measurement) | {noise_floor['partial']:.2f} | |", ""]  # fmt: skip
    (out / "identify_m0.md").write_text("\n".join(md))
    written.append(out / "identify_m0.md")
    print(f"{'param':>7} {'true':>11} {'start':>11} {'fit':>11} {'rel.err':>9} {'rel.std':>9}")
    for row in res.table():
        if row["free"]:
            print(f"{row['name']:>7} {row['true']:11.5g} {row['init']:11.5g} {row['fit']:11.5g} {row['rel_error']:9.2%} "
                  f"{row['rel_std']:9.2%}")  # fmt: skip
    print(f"L2 partial error (2.77) vs measured: {before['partial']:.2f} % -> {after['partial']:.2f} % "
          f"(noise floor {noise_floor['partial']:.2f} %); vs the noise-free outputs {before_clean['partial']:.2f} % -> "
          f"{after_clean['partial']:.2f} %; reduced chi^2 {res.reduced_chi2:.3f}; "
          f"{res.n_evaluations} evaluations, {res.wall_s:.1f} s")  # fmt: skip
    return written


def _task_simplify(args, out: Path) -> list[Path]:
    import jax.numpy as jnp
    import numpy as np

    from ..analysis import identify as idf
    from .. import make_model, simulate
    from ..analysis import sensitivity as sens
    from ..analysis.deviation import l2_deviation, total_deviation
    from ..io import write_json
    from ..plots import comparison_figure

    n_save = 701
    print("M0 clutching reference (compiling M0)")
    ref = simulate(make_model("m0"), "clutching", n_save=n_save)
    t = np.asarray(ref.t)
    y_ref = np.stack([np.asarray(ref.state("p_ch")), np.asarray(ref.state("x_pst"))], axis=1)
    residual = idf.DeviationResidual(jnp.asarray(t), jnp.asarray(y_ref), (0, 2))
    summary = {"task": "simplify", "scenario": "clutching", "reference": "m0", "thesis_fig_3_7_vs_measurement": THESIS_FIG_3_7}
    cols = {"m0": {"t": t, "p_ch": y_ref[:, 0], "x_pst": y_ref[:, 1]}}
    config = config_from(args)
    for name, names in SIMPLIFY.items():
        model = make_model(name)
        problem = sens.make_problem(model, "clutching", names, n_save=n_save)
        res = idf.fit(problem, residual, config=config, max_iter=args.max_iter, progress=not args.no_progress)
        dev = {}
        for tag, lam in (("before", problem.nominal), ("after", res.lam_fit)):
            _, traj = sens.forward_jacobian(problem, jnp.asarray(lam), sens.with_adjoint(config, "forward"))
            y = np.asarray(traj.y)
            e_p, e_x = float(l2_deviation(t, y_ref[:, 0], y[:, 0])), float(l2_deviation(t, y_ref[:, 1], y[:, 2]))
            dev[tag] = {"p_ch": e_p, "x_pst": e_x, "total": float(total_deviation(e_p, e_x))}
            if tag == "after":
                cols[name] = {"t": t, "p_ch": y[:, 0], "x_pst": y[:, 2]}
        summary[name] = {"params": list(names), "fit": res.as_dict(), "deviation_from_m0": dev}
        print(f"{name.upper()} fitted to M0 clutching: total L2 deviation {dev['before']['total']:.2f} % -> "
              f"{dev['after']['total']:.2f} % (p_ch {dev['after']['p_ch']:.2f} %, x_pst {dev['after']['x_pst']:.2f} %); "
              + ", ".join(f"{r['name']} {r['init']:.4g} -> {r['fit']:.4g}" for r in res.table()))  # fmt: skip
    written = [write_json(out / "simplify.json", summary)]
    md = ["# M1 and M2 fitted to M0 (clutching, L2 deviation (3.3) of p_ch and x_pst)", "",
          "| model | fitted parameters (start -> fit) | before: p_ch / x_pst / total [%] | after [%] | thesis Fig. 3.7 (vs measurement) [%] |",
          "|---|---|---|---|---|"]  # fmt: skip
    for name in SIMPLIFY:
        d, th = summary[name]["deviation_from_m0"], THESIS_FIG_3_7[name]
        pars = ", ".join(f"{r['name']} {r['init']:.4g} -> {r['fit']:.4g}" for r in summary[name]["fit"]["parameters"])
        md.append(f"| {name.upper()} | {pars} | " + " / ".join(f"{d['before'][k]:.2f}" for k in ("p_ch", "x_pst", "total"))
                  + " | " + " / ".join(f"{d['after'][k]:.2f}" for k in ("p_ch", "x_pst", "total"))
                  + " | " + " / ".join(f"{th[k]:.2f}" for k in ("p_ch", "x_pst", "total")) + " |")  # fmt: skip
    (out / "simplify.md").write_text("\n".join(md) + "\n")
    written.append(out / "simplify.md")
    written.append(comparison_figure(cols, out / "simplify.png", title="clutching: M0 and the fitted M1, M2 (cf. Fig. 3.4)"))
    return written


def run(args: argparse.Namespace) -> int:
    out = check_output_dir(args.out)
    with user_input():
        config_from(args)
    with staged_output(out) as stage:
        written = []
        if args.task in ("m0", "all"):
            written += _task_m0(args, stage)
        if args.task in ("simplify", "all"):
            written += _task_simplify(args, stage)
    print("wrote " + ", ".join(str(out / p.relative_to(stage)) for p in written))
    return 0

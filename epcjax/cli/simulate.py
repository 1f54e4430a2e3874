"""``epcjax simulate``: run MODEL.md's scenarios and write trajectories, plots and deviations."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ..scenarios import NAMES
from ._common import UsageError, check_output_dir, positive_float, smoothing_spec, solver_name, staged_output, tolerance, user_input

THESIS_DEVIATION = {  # Fig. 3.7, deviations from the bench measurement [%]
    "m0": {"p_ch": 1.23, "x_pst": 2.63, "total": 2.90},
    "m1": {"p_ch": 2.38, "x_pst": 3.43, "total": 4.18},
    "m2": {"p_ch": 3.58, "x_pst": 14.46, "total": 14.90},
}


def register(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="Run a scenario of MODEL.md on M0/M1/M2 and write trajectories (NPZ, CSV), plots (PNG) and deviations (JSON).",
        description="With no options: the clutching scenario on M0, M1 and M2, a comparison plot like "
        "Fig. 3.4 and the L2 deviations (3.3) of M1 and M2 from M0. With --model and --scenario: "
        "one run with plots like Figs. 2.7-2.10.",
    )
    p.add_argument("--model", choices=("m0", "m1", "m2", "all"), default="all",
                   help="model to run (default: all three, compared with M0)")  # fmt: skip
    p.add_argument("--scenario", choices=NAMES, default="clutching", help="scenario of MODEL.md 6 (default: clutching)")
    p.add_argument("--smoothing", type=smoothing_spec, default="default",
                   help="'default', 'hard' (exact switches) or a factor on every default width, e.g. 0.1")  # fmt: skip
    p.add_argument("--rtol", type=tolerance, default=1e-6, help="relative tolerance (default 1e-6)")
    p.add_argument("--atol", type=positive_float, default=1e-6,
                   help="absolute tolerance in units of each state's scale (default 1e-6)")  # fmt: skip
    p.add_argument("--solver", type=solver_name, default="rodas5p",
                   help="rodas5p/rodas4 (Rosenbrock, epcjax.solvers._rosenbrock), ros34pw2 (W-method, for derivatives), kvaerno3/4/5 (diffrax implicit), "
                        "tsit5/dopri5/dopri8 (explicit, non-stiff M2 only) (default rodas5p)")  # fmt: skip
    p.add_argument("--t1", type=positive_float, default=None, help="end time [s] (default: the scenario's horizon)")
    p.add_argument("--dt-save", type=positive_float, default=1e-4, help="output spacing [s] (default 1e-4)")
    p.add_argument("--out", default="epcjax-out", help="output directory (default ./epcjax-out)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _prepare(model_name, scenario, args):
    """The model, scenario setup, horizon, grid and solver settings of one run (raises ValueError on bad input)."""
    from .. import make_model
    from ..scenarios import get_scenario
    from ..solvers import SolverConfig

    model = make_model(model_name, smoothing=args.smoothing)
    setup = get_scenario(scenario).setup(model_name)
    t1 = setup.t1 if args.t1 is None else args.t1
    if not t1 > setup.t0:
        raise ValueError(f"argument --t1: must be > the scenario's start {setup.t0:g} s, got {t1:g}")
    n_save = int(round((t1 - setup.t0) / args.dt_save)) + 1
    if n_save < 2:
        raise ValueError(f"argument --dt-save: must be at most the simulated span {t1 - setup.t0:g} s, got {args.dt_save:g}")
    config = SolverConfig(solver=args.solver, rtol=args.rtol, atol=args.atol)
    return model, setup, t1, n_save, config


def _run_one(model_name, scenario, args, prepared):
    from .. import simulate
    from ..solvers import ROSENBROCK, evaluate_outputs

    model, setup, t1, n_save, config = prepared
    # a tqdm bar over simulated time where the run takes long (the diffrax solvers and the hybrid
    # hard mode); the Rosenbrock path runs M0 clutching in well under a second after compiling
    bar = not args.no_progress and (args.solver not in ROSENBROCK or args.smoothing == "hard")
    if not args.no_progress:
        print(f"{model_name.upper()} {scenario}: compiling and solving ({args.solver}) ...", flush=True)
    t_start = time.perf_counter()
    traj = simulate(model, scenario, t1=t1, n_save=n_save, config=config, progress=bar)
    wall = time.perf_counter() - t_start
    out = evaluate_outputs(model, setup.inputs, traj)
    extra = {}
    if model_name == "m0":
        extra = {f"u_term_{j}": out[f"u_term_{j}"] for j in ("sl", "bl", "se", "be")}
        extra["T_ch"] = out["T_ch"]
    elif "sigma_v" in out:
        extra["sigma_v"] = out["sigma_v"]
    from ..io import trajectory_columns

    cols = trajectory_columns(traj, extra)
    print(f"{model_name.upper()} {scenario}: {int(traj.num_steps)} steps ({int(traj.num_rejected)} rejected), "
          f"{wall:.2f} s wall (incl. compilation) for {t1 - setup.t0:.3g} s simulated")  # fmt: skip
    return cols, traj


def run(args: argparse.Namespace) -> int:
    out = check_output_dir(args.out)
    scenario = args.scenario
    models = ("m0", "m1", "m2") if args.model == "all" else (args.model,)
    prepared = {}
    for name in models:
        if args.model == "all":
            try:
                prepared[name] = _prepare(name, scenario, args)
            except ValueError as err:
                print(f"skipping {name.upper()}: {err}")
        else:
            with user_input():
                prepared[name] = _prepare(name, scenario, args)
    if not prepared:
        raise UsageError(f"no model runs scenario {scenario!r} with these arguments (see the lines above)")
    with staged_output(out) as stage:
        written = _run(args, scenario, prepared, stage)
    print("wrote " + ", ".join(str(out / p.relative_to(stage)) for p in written))
    return 0


def _run(args, scenario, prepared, out: Path) -> list[Path]:
    from ..analysis.deviation import l2_deviation, total_deviation
    from ..io import write_columns, write_json
    from ..plots import chamber_figure, comparison_figure, valve_figure

    written: list[Path] = []
    cols_by_model = {}
    for name, prep in prepared.items():
        try:
            cols, _ = _run_one(name, scenario, args, prep)
        except ValueError as err:
            if args.model == "all":
                print(f"skipping {name.upper()}: {err}")
                continue
            raise
        cols_by_model[name] = cols
        written += write_columns(out / f"{scenario}-{name}", cols)
    if args.model == "all" and "m0" in cols_by_model:
        written.append(comparison_figure(cols_by_model, out / f"{scenario}-comparison.png",
                                         title=f"{scenario}: M0, M1, M2 (cf. Fig. 3.4)"))  # fmt: skip
        ref = cols_by_model["m0"]
        dev = {"scenario": scenario, "reference": "m0", "index": "L2 deviation (3.3) [%]",
               "smoothing": args.smoothing, "rtol": args.rtol, "atol": args.atol}  # fmt: skip
        for name, c in cols_by_model.items():
            if name == "m0":
                continue
            e_p = float(l2_deviation(ref["t"], ref["p_ch"], c["p_ch"]))
            e_x = float(l2_deviation(ref["t"], ref["x_pst"], c["x_pst"]))
            dev[name] = {"p_ch": e_p, "x_pst": e_x, "total": float(total_deviation(e_p, e_x))}
        dev["thesis_fig_3_7_vs_measurement"] = THESIS_DEVIATION
        written.append(write_json(out / f"{scenario}-deviation.json", dev))
        for name in cols_by_model:
            if name != "m0":
                print(f"L2 deviation of {name.upper()} from M0: p_ch {dev[name]['p_ch']:.2f} %, "
                      f"x_pst {dev[name]['x_pst']:.2f} %")  # fmt: skip
    else:
        for name, c in cols_by_model.items():
            if name == "m0":
                written.append(valve_figure(c, out / f"{scenario}-{name}-valves.png",
                                            title=f"{scenario} on M0: valve signals (cf. Figs. 2.7, 2.9)"))  # fmt: skip
            written.append(chamber_figure(c, out / f"{scenario}-{name}-chamber.png",
                                          title=f"{scenario} on {name.upper()}: chamber and piston (cf. Figs. 2.8, 2.10)"))  # fmt: skip
    return written

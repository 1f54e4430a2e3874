"""``epcjax sensitivity``: S(t) = dx/dlambda (4.38) and the normed indices (4.40); Fig. 4.2.

Also home of the solver options shared by the analysis commands (`add_solver_args`,
`config_from`).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ._common import (check_output_dir, int_at_least, nonnegative_float, positive_float, solver_name, staged_output,
                      tolerance, user_input)  # fmt: skip

METHODS = ("forward", "reverse", "equation", "fd")


def add_solver_args(p: argparse.ArgumentParser, rtol: float = 1e-6, solver: str = "rodas5p") -> None:
    p.add_argument("--solver", type=solver_name, default=solver, help=f"solver: rodas5p/rodas4 (Rosenbrock), ros34pw2 (W-method: cheaper derivatives, docs/performance.md), kvaerno3/4/5, tsit5, dopri5, ... (default {solver}, the plant default)")
    p.add_argument("--rtol", type=tolerance, default=rtol, help=f"relative tolerance (default {rtol:g})")
    p.add_argument("--atol", type=positive_float, default=None,
                   help="absolute tolerance in units of each state's scale (default: = rtol)")  # fmt: skip


def config_from(args):
    from ..solvers import SolverConfig

    return SolverConfig(solver=args.solver, rtol=args.rtol, atol=args.rtol if args.atol is None else args.atol)


def parse_names(text: str | None, default):
    from ..analysis.sensitivity import check_names

    if not text:
        return tuple(default)
    return check_names([s.strip() for s in text.split(",") if s.strip()])


def register(sub) -> None:
    from ..scenarios import NAMES

    p = sub.add_parser(
        "sensitivity",
        help="Sensitivity functions S(t) = dx/dlambda (4.38) and normed indices (4.40); --fig42 reproduces Fig. 4.2.",
        description="Writes OUT/sensitivity.npz (t (n_t,), S (n_t, n_states, n_params) in SI units, y, lam, "
        "state_names, param_names), OUT/normed.json (parameter -> state -> normed index (4.40)), "
        "OUT/summary.json and OUT/sensitivity.png. With --fig42: both maximal-flow runs of M2 with the six "
        "parameters of (4.39), the ordering against the thesis', OUT/fig4_2.{json,md,png}.",
    )
    p.add_argument("--model", choices=("m0", "m1", "m2"), default="m2", help="model (default m2)")
    p.add_argument("--scenario", choices=NAMES, default="m2-disengage-max",
                   help="scenario of MODEL.md 6 (default m2-disengage-max)")  # fmt: skip
    p.add_argument("--params", default=None,
                   help="comma-separated MODEL.md symbols (default: the six of Fig. 4.2: A_pst,T_amb,V_d,k_pst,m_pst,p_amb)")  # fmt: skip
    p.add_argument("--method", choices=METHODS, default="forward",
                   help="forward (jacfwd), reverse (jacrev, checkpointed adjoint), equation (augmented ODE (4.38)) "
                   "or fd (central differences; give a tight --rtol) (default forward)")  # fmt: skip
    p.add_argument("--t0", type=nonnegative_float, default=None, help="start of the part of the scenario to use [s]")
    p.add_argument("--t1", type=positive_float, default=None, help="end time [s] (default: the scenario's horizon)")
    p.add_argument("--n-save", type=int_at_least(2), default=201, help="output grid points (default 201)")
    p.add_argument("--fig42", action="store_true", help="reproduce Fig. 4.2 (M2, both directions)")
    add_solver_args(p)
    p.add_argument("--out", default="epcjax-out/sensitivity", help="output directory (default epcjax-out/sensitivity)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _s_figure(res, path, title):
    from ..plots import pyplot

    import numpy as np

    plt = pyplot()
    n = len(res.state_names)
    fig, axes = plt.subplots(n, 1, figsize=(8, 1.9 * n + 1), sharex=True, squeeze=False)
    span = np.ptp(res.y, axis=0)
    for j, ax in enumerate(axes[:, 0]):
        for k, pn in enumerate(res.param_names):
            ax.plot(res.t, res.S[:, j, k] * res.lam[k] / (span[j] if span[j] > 0 else 1.0), lw=1.1, label=pn)
        ax.set_ylabel(f"S {res.state_names[j]}\n* lam / range")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def run(args: argparse.Namespace) -> int:
    from .. import make_model
    from ..analysis import sensitivity as sens

    out = check_output_dir(args.out)
    with user_input():
        config = config_from(args)
    with user_input("--params"):
        names = parse_names(args.params, sens.FIG42_PARAMS)
    if args.fig42:
        with user_input():
            model = make_model("m2")
            problems = {sc: sens.make_problem(model, sc, names, n_save=args.n_save)
                        for sc in ("m2-disengage-max", "m2-engage-max")}  # fmt: skip
        with staged_output(out) as stage:
            _fig42(args, stage, config, names, problems)
        print(f"wrote {out / 'fig4_2.json'}, {out / 'fig4_2.md'}, {out / 'fig4_2.png'} and per-run sensitivity.npz/normed.json")
        return 0
    with user_input():
        model = make_model(args.model)
        problem = sens.make_problem(model, args.scenario, names, t0=args.t0, t1=args.t1, n_save=args.n_save)
    with staged_output(out) as stage:
        written = _run(args, stage, config, names, problem)
    print("wrote " + ", ".join(str(out / p.relative_to(stage)) for p in written))
    return 0


def _run(args, out: Path, config, names, problem) -> list[Path]:
    from ..analysis import sensitivity as sens
    from ..io import write_json

    if args.method == "fd" and float(config.rtol) > 1e-9:
        print(f"warning: central differences at rtol {float(config.rtol):g} carry the solver error / h "
              "(1e-5..1e-2 relative at 1e-6); use --rtol 1e-12 for a reference")  # fmt: skip
    print(f"{args.model.upper()} {args.scenario}: S(t) for {', '.join(names)} by {args.method} "
          f"({args.solver}, rtol {float(config.rtol):g}); the first call compiles")  # fmt: skip
    start = time.perf_counter()
    res = sens.sensitivity(problem, args.method, config)
    wall = time.perf_counter() - start
    written = res.save(out)
    normed = res.normed_dict()
    scores = {p: sum(normed[p].values()) / len(normed[p]) for p in names}
    summary = {"model": args.model, "scenario": args.scenario, "method": args.method, "params": list(names),
               "lam": dict(zip(names, res.lam.tolist())), "solver": args.solver, "rtol": float(config.rtol),
               "atol": float(config.atol), "t0": float(problem.t0), "t1": float(problem.t1), "n_t": int(res.t.size),
               "num_steps": res.num_steps, "wall_s_incl_compile": wall, "normed_index": normed,
               "ordering_by_mean_over_states": sens.ranking(scores)}  # fmt: skip
    written.append(write_json(out / "summary.json", summary))
    written.append(sens.figure_4_2({f"{args.model.upper()} {args.scenario}": res}, out / "sensitivity.png"))
    written.append(_s_figure(res, out / "S.png", f"{args.model.upper()} {args.scenario}: S(t) lam / range ({args.method})"))
    print(f"{res.num_steps} steps, {wall:.2f} s (incl. compilation); ordering: {' > '.join(summary['ordering_by_mean_over_states'])}")
    return written


def _fig42(args, out: Path, config, names, problems) -> None:
    """Both maximal-flow runs, the six parameters of (4.39), ordering vs Section 4.6."""
    import numpy as np
    from tqdm.auto import tqdm

    from ..analysis import sensitivity as sens
    from ..io import write_json

    runs = {}
    for sc in tqdm(tuple(problems), desc="Fig. 4.2 runs", disable=args.no_progress):
        pr = problems[sc]
        res = sens.sensitivity(pr, args.method, config)
        res.save(out / sc)
        runs[sc] = res
    per_run = {sc: r.normed_dict() for sc, r in runs.items()}
    both = {p: float(np.mean([per_run[sc][p][s] for sc in runs for s in runs[sc].state_names])) for p in names}
    per_state = {s: sens.ranking({p: float(np.mean([per_run[sc][p][s] for sc in runs])) for p in names})
                 for s in runs["m2-disengage-max"].state_names}  # fmt: skip
    order = sens.ranking(both)
    thesis = [p for p in sens.THESIS_ORDER if p in names]
    result = {"method": args.method, "solver": args.solver, "rtol": float(config.rtol), "params": list(names),
              "normed_index": per_run, "score_mean_over_states_and_runs": both, "ordering": order,
              "ordering_per_state": per_state,
              "ordering_per_run": {sc: sens.ranking({p: float(np.mean(list(per_run[sc][p].values()))) for p in names})
                                   for sc in runs},
              "thesis_ordering": thesis, "kendall_tau_vs_thesis": sens.kendall_tau(order, thesis)}  # fmt: skip
    write_json(out / "fig4_2.json", result)
    lines = ["| parameter | " + " | ".join(f"{sc.split('-')[1]} {s}" for sc in runs for s in runs[sc].state_names)
             + " | mean | rank | thesis rank |", "|---" * (2 + 3 * len(runs) + 2) + "|"]  # fmt: skip
    for p in order:
        cells = [f"{100 * per_run[sc][p][s]:.2f}" for sc in runs for s in runs[sc].state_names]
        lines.append(f"| {p} | " + " | ".join(cells) + f" | {100 * both[p]:.2f} | {order.index(p) + 1} | "
                     f"{thesis.index(p) + 1 if p in thesis else '-'} |")  # fmt: skip
    (out / "fig4_2.md").write_text("Normed sensitivity (4.40) [%] of M2, maximal mass flow\n\n" + "\n".join(lines) + "\n")
    sens.figure_4_2({f"M2 {sc}": r for sc, r in runs.items()}, out / "fig4_2.png",
                    title="Normed sensitivity of the states (cf. Fig. 4.2)")  # fmt: skip
    print("\n".join(lines))
    print(f"ordering: {' > '.join(order)}\nthesis:   {' > '.join(thesis)}  (Kendall tau {result['kendall_tau_vs_thesis']:.2f})")

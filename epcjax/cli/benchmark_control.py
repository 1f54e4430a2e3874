"""``epcjax benchmark-control``: Table 5.1 - the controllers of Chapter 5 on the tests of Section 5.6."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import UsageError, check_output_dir, staged_output


def register(sub) -> None:
    p = sub.add_parser(
        "benchmark-control",
        help="Reproduce Table 5.1: LQ, H-inf, SMC on M2; SMC1-3 (static/dynamic mass-flow decomposition) and "
        "SMC4 (observer + noise) on M0; writes table5_1.json/.md, NPZ per run and figures like Figs. 5.14-5.17.",
        description="Runs the step test (9 s) and the engagement test (18 s) of Section 5.6 for each controller "
        "and writes DIR/table5_1.json (the 18 indices of MODEL.md 7 with |eps|_2 as the mean absolute error "
        "in % of X100, chi, spec_pass, the printed and RMS forms of (5.30) as eps2_printed_*/eps2_rms_*, "
        "actuations, air_kg), DIR/table5_1.md (beside the thesis' numbers), DIR/<controller>-<test>.npz and "
        "DIR/fig5.*.png. Each M0 controller takes about a minute on a 2-core CPU; --quick shortens the tests "
        "(one step, one jump) for a smoke run.",
    )
    p.add_argument("--controllers", default="all",
                   help="comma-separated subset of LQ,Hinf,SMC,SMC1,SMC2,SMC3,SMC4 and the extras "
                        "SMCfull,SMC1m1,SMC3m1 (default: the seven of Table 5.1)")  # fmt: skip
    p.add_argument("--quick", action="store_true", help="shortened tests (4.5 s step test, 3 s engagement test)")
    p.add_argument("--out", default="epcjax-out/control", help="output directory (default ./epcjax-out/control)")
    p.add_argument("--measure-lut", action="store_true",
                   help="re-measure the valve characteristics on M0 first (about 20 min) and write them to "
                        "DIR/valve_lut.npz (the packaged table is used otherwise)")  # fmt: skip
    p.add_argument("--merge", action="store_true",
                   help="keep the other controllers' results already in DIR (table5_1.json, NPZ) and rewrite the "
                        "table and figures with them (run the slow M0 controllers in separate processes)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import warnings

    warnings.filterwarnings("ignore", category=FutureWarning)
    from ..control import benchmark as B
    from ..control.massflow import load_lut, measure_lut, save_lut
    from ..control.plots import valve_characteristics_figure

    if args.controllers == "all":
        names = list(B.CONTROLLERS)
    else:
        names = [c.strip() for c in args.controllers.split(",") if c.strip()]
        bad = [c for c in names if c not in B.CONTROLLERS + B.EXTRA]
        if bad or not names:
            raise UsageError(f"argument --controllers: unknown controller(s) {bad}; choose from "
                             f"{', '.join(B.CONTROLLERS + B.EXTRA)}")  # fmt: skip
    out = check_output_dir(args.out)
    with staged_output(out) as stage:
        written = _run(args, names, stage, out)
    print("wrote " + ", ".join(str(out / p.relative_to(stage)) for p in written[:6])
          + (f" and {len(written) - 6} more" if len(written) > 6 else ""))  # fmt: skip
    return 0


def _run(args, names, out: Path, previous: Path) -> list[Path]:
    """Run ``names`` writing into ``out``; ``previous`` holds the results that --merge keeps."""
    from ..control import benchmark as B
    from ..control.massflow import load_lut, measure_lut, save_lut
    from ..control.plots import valve_characteristics_figure

    written = []
    if args.measure_lut:
        lut, raw = measure_lut(progress=not args.no_progress)
        written.append(save_lut(lut, out / "valve_lut.npz", raw))
    else:
        lut = load_lut()
    for size, fig in ((0, "5.10"), (1, "5.11")):
        written.append(valve_characteristics_figure(lut, out / f"fig{fig}-valve-{('small', 'big')[size]}.png", size,
                                                    title=f"{('small', 'big')[size]} SMV on M0 (cf. Fig. {fig})"))  # fmt: skip
    results, evals = {}, {}
    for c in names:
        results[c] = B.run_controller(c, quick=args.quick, progress=not args.no_progress)
        evals[c] = B.evaluate(results[c])
        e = evals[c]
        ok = sum(e["spec_pass"].values())
        tm = e["timing"]
        walls = ", ".join(f"{t} {v['wall_s']:.1f} s" for t, v in tm.items())
        print(f"{c:5s} chi {e['chi']:.3f}  spec {ok}/18  actuations {e['actuations']}  air {1e3 * e['air_kg']:.2f} g"
              f"  ({walls})", flush=True)  # fmt: skip
    if args.merge:
        prev_r, prev_e = B.load_previous(previous, skip=names)
        results = {**prev_r, **results}
        evals = {**prev_e, **evals}
    written += B.write_results(out, results, evals, {"quick": args.quick, "controllers": list(evals)})
    print(B.table_markdown(evals))
    return written

"""``epcjax benchmark-policies``: SMC3 and SMC4 vs the PPO and gradient-trained policies on M0."""

from __future__ import annotations

import argparse

from epcjax.cli import int_at_least, nonnegative_float, unit_fraction


def register(sub) -> None:
    p = sub.add_parser(
        "benchmark-policies",
        help="Evaluate SMC3, SMC4, a PPO and a gradient-trained policy on the Section 5.6 tests on M0 (Markdown + JSON + "
        "plots).",
        description="Nominal plant plus held-out randomised plants; writes OUT/policies.json, OUT/policies.md and "
        "OUT/policies-<test>.png. Expensive on a CPU: about 10 ms per M0 step and policy.",
    )
    p.add_argument("--ppo", default=None, help="PPO checkpoint directory")
    p.add_argument("--apg", default=None, help="gradient-trained (APG) checkpoint directory")
    p.add_argument("--extra", action="append", default=[], metavar="NAME=DIR", help="more checkpoints")
    p.add_argument("--pulse", action="append", default=[], metavar="NAME=FRACTION",
                   help="policy NAME (SMC3, SMC4, PPO, APG or an --extra name) once more behind the env's sigma-delta "
                        "modulator with this pulse fraction in (0, 1] (EnvParams.pulse_fraction; repeatable)")
    p.add_argument("--plants", type=int_at_least(1), default=4, help="held-out randomised plants (default 4)")
    p.add_argument("--randomize", type=unit_fraction, default=0.5, help="randomisation strength (default 0.5)")
    p.add_argument("--noise", type=nonnegative_float, nargs="+", default=[0.1],
                   help="sensor noise factor(s) on Table 2.7; several: one randomised setting each, on the same plants "
                        "(default 0.1)")
    p.add_argument("--recipe-run", default=None, metavar="DIR",
                   help="add the validation-selected policy of every seed of an `epcjax train --recipe` run "
                        "(DIR/seed-S/best) as rows 'seed S'")
    p.add_argument("--integrator", choices=("adaptive", "split"), default="adaptive",
                   help="M0's plant step: the monolithic adaptive Rodas5P (default; the stored results before the "
                        "recipe) or the split scheme (M0's registered default, faster in a batch)")
    p.add_argument("--plot", action="append", default=[], metavar="NAME",
                   help="policies of the Section 5.6 figures section56-<test>.png (repeatable; default all)")
    p.add_argument("--quick", action="store_true", help="first 3 s of each test only")
    p.add_argument("--no-smc", action="store_true", help="leave out SMC3 and SMC4")
    p.add_argument("--out", default="epcjax-out/policies", help="output directory (default epcjax-out/policies)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def parse_checkpoints(args) -> dict:
    """``{name: folder}`` of --ppo, --apg and --extra; `epcjax.cli.UsageError` for a malformed or missing one."""
    from pathlib import Path

    from epcjax.cli import UsageError

    ck = {"PPO": args.ppo, "APG": args.apg}
    for e in args.extra:
        if "=" not in e:
            raise UsageError(f"--extra takes NAME=DIR, got {e!r}")
        k, v = e.split("=", 1)
        ck[k] = v
    if getattr(args, "recipe_run", None) is not None:
        run = Path(args.recipe_run)
        seeds = sorted(run.glob("seed-*/best/policy.json"), key=lambda q: int(q.parent.parent.name.split("-")[1]))
        if not seeds:
            raise UsageError(f"argument --recipe-run: no seed-S/best checkpoint under {str(run)!r}")
        for q in seeds:
            ck[q.parent.parent.name.replace("-", " ")] = str(q.parent)
    for name, path in ck.items():
        if path is not None and not (Path(path) / "policy.json").is_file():
            option = {"PPO": "--ppo", "APG": "--apg"}.get(name, "--extra")
            raise UsageError(f"argument {option}: no checkpoint at {path!r} (expected policy.json and policy.npz)")
    return ck


def parse_pulses(args, names) -> list[tuple[str, float]]:
    """The --pulse rows as ``(name, fraction)``; `epcjax.cli.UsageError` unless NAME is a policy, 0 < FRACTION <= 1."""
    import math

    from epcjax.cli import UsageError

    pulses = []
    for e in args.pulse:
        name, sep, frac = e.rpartition("=")
        try:
            value = float(frac)
        except ValueError:
            sep = ""
        if not sep or not name:
            raise UsageError(f"--pulse takes NAME=FRACTION, got {e!r}")
        if name not in names:
            raise UsageError(f"argument --pulse: {e!r} names policy {name!r}, which is not among {sorted(names)}")
        if not (math.isfinite(value) and 0.0 < value <= 1.0):
            raise UsageError(f"argument --pulse: a pulse fraction must lie in (0, 1], got {frac} for {name!r}")
        pulses.append((name, value))
    return pulses


def run(args: argparse.Namespace) -> int:
    """Check checkpoints, pulses and the output folder, then evaluate into a staged folder."""
    from epcjax.cli import UsageError, check_output_dir, staged_output

    from training.benchmark import pulse_name

    ck = parse_checkpoints(args)
    names = {k for k, v in ck.items() if v is not None} | (set() if args.no_smc else {"SMC3", "SMC4"})
    pulses = parse_pulses(args, names)
    unknown = [n for n in args.plot if n not in names and n not in {pulse_name(k, f) for k, f in pulses}]
    if unknown:
        raise UsageError(f"argument --plot: {unknown[0]!r} is not among the policies {sorted(names)}")
    out = check_output_dir(args.out)
    from epcjax.cli import user_input
    from training.benchmark import load_policies, m0_env, run_benchmark, table_markdown

    with user_input():  # damaged checkpoints, or ones of another env or action coding, before anything runs
        core, params = m0_env(integrator=args.integrator)
        load_policies(ck, core, params)

    with staged_output(out) as stage:
        res = run_benchmark(ck, out_dir=stage, pulses=pulses, n_plants=args.plants, randomize=args.randomize,
                            noise=tuple(args.noise), t_max=3.0 if args.quick else None, include_smc=not args.no_smc,
                            progress=not args.no_progress, integrator=args.integrator, plot_policies=tuple(args.plot))  # fmt: skip
    print(table_markdown(res))
    print(f"wrote {args.out}/policies.json, {args.out}/policies.md, {args.out}/policies-*.png, "
          f"{args.out}/section56-*.png")
    return 0

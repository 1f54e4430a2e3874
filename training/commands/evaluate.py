"""``epcjax evaluate CHECKPOINT``: a trained policy on the Section 5.6 tests (Table 5.1 indices)."""

from __future__ import annotations

import argparse

from epcjax.cli import existing_dir, int_at_least, nonnegative_float, unit_fraction
from epcjax.io import dumps


def register(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="Evaluate a policy checkpoint on the Section 5.6 step and engagement tests (indices, chi, actuations, air).",
        description="Runs the policy in the chosen env (default M0 with the dynamic decomposition) and writes "
        "OUT/eval.json, OUT/eval.md and OUT/eval-<test>.png.",
    )
    p.add_argument("checkpoint", type=existing_dir,
                   help="a checkpoint directory written by 'epcjax train' (policy.json + policy.npz)")  # fmt: skip
    p.add_argument("--model", choices=("m0", "m1", "m2"), default="m0", help="plant to evaluate on (default m0)")
    p.add_argument("--seeds", type=int_at_least(1), default=1, help="noise/plant draws (default 1)")
    p.add_argument("--randomize", type=unit_fraction, default=0.0, help="domain randomisation in [0, 1] (default 0)")
    p.add_argument("--noise", type=nonnegative_float, default=0.0, help="sensor noise factor on Table 2.7 (default 0)")
    p.add_argument("--pulse-fraction", type=float, default=0.0,
                   help="M0/M1: the sigma-delta modulator's pulse threshold in [0, 1] in front of the flow action "
                        "(EnvParams.pulse_fraction; default 0 = off)")
    p.add_argument("--quick", action="store_true", help="first 3 s of each test only")
    p.add_argument("--out", default=None, help="output directory (default CHECKPOINT/eval)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def load_checkpoint(path: str):
    """``(policy, meta)`` of a checkpoint folder; `epcjax.cli.UsageError` if it is not one."""
    from epcjax.cli import UsageError, message_of
    from training.policy import load

    try:
        return load(path)
    except (OSError, KeyError, ValueError) as err:
        raise UsageError(f"argument checkpoint: {str(path)!r} is not a readable checkpoint: {message_of(err)}") from err


def run(args: argparse.Namespace) -> int:
    """Check the checkpoint, the env settings and the output folder, then evaluate into a staged folder."""
    from pathlib import Path

    import jax

    from epcjax.cli import UsageError, check_output_dir, staged_output, user_input
    from envs.gym_env import build
    from training.benchmark import json_default, obs_kwargs, plots, table_markdown
    from training.evaluate import ObsPolicy, evaluate_tests, summarize

    pol, meta = load_checkpoint(args.checkpoint)
    action = "sigma" if args.model == "m2" else "flow"
    if args.model == "m2" and args.pulse_fraction != 0.0:
        raise UsageError(f"--pulse-fraction is for the flow action of M0/M1 (M2 has no valve pulses), got {args.pulse_fraction}")
    with user_input():
        core, params = build(args.model, action=action, n_sub=5, randomize=args.randomize, noise=args.noise,
                             pulse_fraction=args.pulse_fraction, **obs_kwargs(meta))  # the policy's observation
    if pol.weights[0].shape[0] != core.obs_dim:
        raise UsageError(f"the policy expects {pol.weights[0].shape[0]} observations, the {args.model} env gives {core.obs_dim}")
    out = check_output_dir(args.out if args.out else Path(args.checkpoint) / "eval")
    keys = jax.random.split(jax.random.PRNGKey(0), args.seeds)
    if meta.get("residual"):  # SMC + learned correction (training.residual)
        from training.residual import wrap

        with user_input():
            policy = wrap(core, params, pol, meta)
    else:
        policy = ObsPolicy(pol)
    ev = evaluate_tests(core, params, policy, keys, t_max=3.0 if args.quick else None,
                        progress=not args.no_progress, desc=meta.get("algo", "policy"))  # fmt: skip
    name = meta.get("algo", "policy").upper() + (f"+{meta['residual']}" if meta.get("residual") else "")
    if args.pulse_fraction > 0:
        from training.benchmark import pulse_name

        name = pulse_name(name, args.pulse_fraction)
    res = {"settings": {"eval": {"randomize": args.randomize, "noise": args.noise, "members": args.seeds}},
           "policies": {name: {"eval": {"summary": summarize(ev["members"]), "wall_s": ev["wall_s"]}}}}  # fmt: skip
    with staged_output(out) as stage:
        (stage / "eval.json").write_text(dumps(res, indent=2, default=json_default))
        (stage / "eval.md").write_text(table_markdown(res))
        pngs = [out / p.relative_to(stage) for p in plots({name: ev["logs"]}, stage)]
    s = res["policies"][name]["eval"]["summary"]
    print(f"chi {s['chi']['mean']}, actuations {s['actuations']['mean']}, air {s['air_kg']['mean']} kg, "
          f"all spec entries met: {100 * s['all_spec_fraction']:.0f} %, all but the two eps2: "
          f"{100 * s['all_spec_but_eps2_fraction']:.0f} %")
    print(f"wrote {out / 'eval.json'}, {out / 'eval.md'}, " + ", ".join(str(p) for p in pngs))
    return 0

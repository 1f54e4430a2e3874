"""``epcjax train``: PPO (rejax) or gradient-based BPTT training of a valve policy."""

from __future__ import annotations

import argparse

from epcjax.cli import float_in, int_at_least, nonnegative_float, positive_float, unit_fraction


def model_of(env: str) -> str:
    """The plant of an env id: ``epcjax/ClutchM1-v0`` -> ``"m1"`` (case-insensitive)."""
    low = env.lower()
    return low.split("clutch")[-1][:2] if "clutch" in low else low


def env_id(text: str) -> str:
    """An argparse ``type=``: an env id of one of the three clutch plants."""
    if model_of(text) not in ("m0", "m1", "m2"):
        raise argparse.ArgumentTypeError(
            f"must be epcjax/ClutchM0-v0, epcjax/ClutchM1-v0 or epcjax/ClutchM2-v0, got {text!r}")
    return text


def register(sub) -> None:
    p = sub.add_parser(
        "train",
        help="Train a valve policy on a clutch env: PPO (rejax) or BPTT through the differentiable plant (APG).",
        description="Writes OUT/log.csv, OUT/checkpoint/ (last policy), OUT/best/ (best evaluation), "
        "OUT/train.json and OUT/learning_curve.png. Needs the 'rl' extra for --algo ppo.",
    )
    p.add_argument("--recipe", default=None, metavar="NAME|FILE",
                   help="run a staged training recipe (training/recipes/NAME.toml, e.g. m0-pwm, or a .toml path) "
                        "for its seeds, resuming what OUT already holds; every setting comes from the recipe "
                        "(only --seeds, --out, --no-progress apply)")
    p.add_argument("--seeds", default=None, metavar="S,S,...",
                   help="--recipe: the seeds to train (default: the recipe's)")
    p.add_argument("--env", type=env_id, default="epcjax/ClutchM1-v0",
                   help="env id: epcjax/ClutchM1-v0 (default), epcjax/ClutchM2-v0, epcjax/ClutchM0-v0 (slow)")  # fmt: skip
    p.add_argument("--algo", choices=("ppo", "apg"), default="ppo", help="ppo (rejax) or apg (BPTT, M2/M1)")
    p.add_argument("--steps", type=int_at_least(1), default=1_000_000, help="PPO: total env steps (default 1e6)")
    p.add_argument("--iterations", type=int_at_least(1), default=300, help="APG: optimiser steps (default 300)")
    p.add_argument("--num-envs", type=int_at_least(1), default=32,
                   help="parallel envs (PPO) / batch (APG) (default 32)")  # fmt: skip
    p.add_argument("--horizon", type=int_at_least(1), default=50, help="APG: BPTT window in 5 ms steps (default 50)")
    p.add_argument("--lr", type=positive_float, default=None, help="learning rate (default 3e-4 PPO, 1e-3 APG)")
    p.add_argument("--randomize", type=unit_fraction, default=0.0,
                   help="domain randomisation in [0, 1] of V_d, the clutch characteristic scale, friction, IC2 (default 0)")
    p.add_argument("--noise", type=nonnegative_float, default=0.0, help="sensor noise factor on Table 2.7 (default 0)")
    p.add_argument("--residual", default=None, metavar="SMC",
                   help="APG: train a correction on top of this Table 5.1 SMC tuning (e.g. SMC3) instead of a policy "
                   "from scratch (training.residual)")
    p.add_argument("--residual-scale", type=float_in(0.0, 2.0, lo_open=True), default=0.5,
                   help="APG --residual: largest correction, in action units (default 0.5)")
    p.add_argument("--residual-mode", choices=("action", "reference", "gain", "gain-gate"), default="action",
                   help="APG --residual: add the correction to the SMC's action or to the reference it tracks, scale "
                        "the reference (gain), or scale it and gate the SMC's action (gain-gate)")
    p.add_argument("--w-act-smooth", type=nonnegative_float, default=0.0,
                   help="APG: cost weight of a smooth count of intervals with a nonzero command, a^2/(a^2+eps^2) (default 0)")
    p.add_argument("--w-band", type=nonnegative_float, default=0.0,
                   help="APG: weight of max(|e| - 4 %%, 0)^2 per step once the reference has not jumped for 0.3 s "
                        "(the Section 5.6 +/-5 %% band; default 0)")
    p.add_argument("--act-eps", type=positive_float, default=0.01,
                   help="APG --w-act-smooth: its eps in action units (default 0.01)")  # fmt: skip
    p.add_argument("--w-residual", type=nonnegative_float, default=0.0,
                   help="APG --residual: cost weight of the squared correction per step (default 0)")
    p.add_argument("--residual-causal", action="store_true",
                   help="APG --residual: hide the future reference (preview) from the correction")
    p.add_argument("--residual-preview-keep", type=int_at_least(1), default=None, metavar="K",
                   help="APG --residual: the correction sees only the first K reference preview samples")
    p.add_argument("--fast-compile", action="store_true",
                   help="compile with XLA's backend optimisation off: a shorter compile, slower steps (short runs)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    p.add_argument("--out", default="epcjax-out/train", help="output directory (default epcjax-out/train)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run, _defaults={a.dest: a.default for a in p._actions})


def _run_recipe(args: argparse.Namespace) -> int:
    """``--recipe``: check that no other training option was given, load the recipe and the
    output folder (a run of another recipe is refused), then train or resume every seed."""
    import json

    from epcjax.cli import UsageError, check_output_dir, user_input

    from . import require_rl

    own = {"recipe", "seeds", "out", "no_progress", "debug", "no_compile_cache", "func", "_prog", "_defaults"}
    given = sorted(k for k, v in vars(args).items() if k not in own and args._defaults.get(k, v) != v)
    if given:
        raise UsageError(f"--recipe takes every setting from the recipe; drop {', '.join('--' + g.replace('_', '-') for g in given)}")
    require_rl("--recipe")
    from training.recipe import load_recipe
    from training.recipe_run import CheckpointError, check_out, run_recipe

    with user_input("--recipe"):
        recipe = load_recipe(args.recipe)
    seeds = None
    if args.seeds is not None:
        try:
            seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
        except ValueError:
            seeds = []
        if not seeds or any(x < 0 for x in seeds):
            raise UsageError(f"argument --seeds: expected comma-separated integers >= 0, got {args.seeds!r}")
    out = check_output_dir(args.out)
    try:
        check_out(out, recipe)
        summary = run_recipe(recipe, out, seeds=seeds, progress=not args.no_progress)
    except CheckpointError as err:
        raise UsageError(str(err)) from err
    best = {s: (v["best"] or {}).get("score") for s, v in summary.items()}
    print(json.dumps({"recipe": recipe.name, "best_validation_score": best}, indent=1))
    print(f"wrote {out}/recipe.json, {out}/summary.json and per seed {out}/seed-S/ (best/, checkpoint/, log.csv, "
          "learning_curve.png, state-STAGE-CHUNK.eqx)")
    return 0


def run(args: argparse.Namespace) -> int:
    """Check the arguments and the output folder, then train (the run writes OUT as it goes)."""
    import json

    if args.recipe is not None:
        return _run_recipe(args)
    if args.seeds is not None:
        from epcjax.cli import UsageError

        raise UsageError("--seeds applies to --recipe; use --seed for a single run")

    from epcjax.cli import UsageError, check_output_dir, user_input

    from . import require_rl

    model = model_of(args.env)
    if args.residual is not None and args.algo != "apg":
        raise UsageError("--residual trains with --algo apg")
    if args.algo == "apg" and model == "m0":
        raise UsageError("--algo apg trains on the smooth plants M2 or M1 (M0's on/off valves have no useful gradient)")
    if args.algo == "ppo":
        require_rl("--algo ppo")
    out = check_output_dir(args.out)
    if args.algo == "ppo":
        from training.ppo import train_config, train_ppo

        kw = {} if args.lr is None else {"learning_rate": args.lr}
        with user_input():
            env_kw = dict(train_config(model), randomize=args.randomize, noise=args.noise)
        res = train_ppo(args.env, out_dir=out, total_timesteps=args.steps, seed=args.seed, num_envs=args.num_envs,
                        progress=not args.no_progress, env_kwargs=env_kw, fast_compile=args.fast_compile, **kw)  # fmt: skip
    else:
        from training.apg import env_config, train_apg

        with user_input():
            env_kw = dict(env_config(model), randomize=args.randomize, noise=args.noise)
        res = train_apg(model, out_dir=out, env_kwargs=env_kw, iterations=args.iterations, batch=args.num_envs, horizon=args.horizon,
                        lr=1e-3 if args.lr is None else args.lr, seed=args.seed, progress=not args.no_progress,
                        residual=args.residual, residual_scale=args.residual_scale,
                        residual_mode=args.residual_mode, w_residual=args.w_residual,
                        residual_causal=args.residual_causal, residual_preview_keep=args.residual_preview_keep,
                        w_act_smooth=args.w_act_smooth, act_eps=args.act_eps, w_band=args.w_band, fast_compile=args.fast_compile)  # fmt: skip
    from training.plots import learning_curve

    png = learning_curve(res["log"], out / "learning_curve.png", title=f"{args.algo.upper()} on {args.env}")
    print(json.dumps({"final_return": res["final_return"], "best_return": res["best_return"], "wall_s": res["wall_s"],
                      "compile_s": res["compile_s"]}, indent=1))  # fmt: skip
    print(f"wrote {out}/log.csv, {out}/checkpoint, {out}/best, {out}/train.json, {png}")
    return 0

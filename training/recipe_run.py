"""Running a training recipe: PPO in stages, validation, selection, a resumable state.

`run_recipe` trains every seed of a `training.recipe.Recipe`:

1. each stage runs `training.ppo.build_ppo`'s jitted chunks; a later stage starts from the
   previous stage's actor, critic, optimiser state and running normalisation statistics on a
   fresh env (the default recipe: an M1 identified to M0 with PWM valves and domain
   randomisation, then the M0 env itself);
2. after the stage ends, and every ``validate_every`` chunks, the deterministic policy runs both
   Section 5.6 tests on the validation plants (M0, PRNG keys ``split(PRNGKey(VALIDATION_SEED),
   plants)``; never the benchmark's held-out keys `training.benchmark.HELD_OUT_SEED`); the
   best-scoring policy (`validation_score`) is the seed's ``best/``;
3. after every chunk the full training state (rejax's train state: weights, optimiser moments,
   normalisation statistics, env states, PRNG key) is written with
   `equinox.tree_serialise_leaves`, with the log, atomically: a killed run resumes from its last
   chunk and produces the same result.

Per seed, ``OUT/seed-S/``: ``state-STAGE-CHUNK.eqx`` + ``progress.json`` (resume), ``log.csv``
(one row per chunk: stage, env steps, evaluation return, validation score, the wall time of the
chunk and of its validation), ``learning_curve.png``,
``checkpoint/`` (last policy), ``best/`` (validation-selected), ``STAGE-end/`` (each stage's last
policy). ``OUT/recipe.json`` records the recipe; resuming with another recipe is refused.
"""

from __future__ import annotations

import io
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from epcjax.io import dumps

from .common import check_int, json_default, jsonable, write_csv
from .recipe import Recipe, Stage, stage_env_kwargs

LOG_FLOATS = ("val_score", "val_spec_met")  # a log row's fields that are NaN at a chunk without validation

VALIDATION_SEED = 80_000  # validation plants: split(PRNGKey(80000), plants); the benchmark holds out 90000
_STATE_VERSION = 1


class CheckpointError(ValueError):
    """A training state or output folder that cannot be resumed: missing, corrupt, or of another
    recipe, env, action coding or network (the message names the file and what to do)."""


# --------------------------------------------------------------------------- validation


def validation_env(recipe: Recipe):
    """``(core, params, keys)`` of the validation: the benchmark's M0 env
    (`training.benchmark.m0_env`, split scheme, the recipe's observation keywords) with the
    recipe's validation randomisation and noise, and the plants' PRNG keys
    ``split(PRNGKey(VALIDATION_SEED), plants)``."""
    import jax

    from .benchmark import OBS_KEYS, m0_env

    core, params = m0_env(integrator="split", **{k: recipe.env[k] for k in OBS_KEYS if k in recipe.env})
    v = recipe.validation
    params = params.replace(randomize=float(v["randomize"]), noise=float(v["noise"]))
    return core, params, jax.random.split(jax.random.PRNGKey(VALIDATION_SEED), int(v["plants"]))


def validation_score(members: list[dict]) -> dict:
    """The selection score of a policy from its per-plant `epcjax.control.benchmark.evaluate`
    results: ``score`` = the mean over plants of chi (5.31), a plant with an undefined index
    (chi NaN: a transition never completed) counting 0; also ``chi`` (per plant),
    ``spec_met`` (spec entries met, of 18, per plant), ``actuations`` and ``air_g`` (means)."""
    from .benchmark import spec_met

    chis = [float(m["chi"]) if m.get("chi") is not None and math.isfinite(float(m["chi"])) else float("nan")
            for m in members]  # fmt: skip
    met = [sum(spec_met(m).values()) for m in members]
    score = float(np.mean([c if math.isfinite(c) else 0.0 for c in chis]))
    return {"score": score, "chi": chis, "spec_met": met,
            "actuations": float(np.mean([m["actuations"] for m in members])),
            "air_g": float(1e3 * np.mean([m["air_kg"] for m in members]))}  # fmt: skip


def validate(policy, recipe: Recipe, progress: bool = False) -> dict:
    """`validation_score` of ``policy`` (an `training.policy.MLPPolicy`) on both Section 5.6 tests
    on the validation plants (`validation_env`)."""
    from .evaluate import ObsPolicy, evaluate_tests

    core, params, keys = validation_env(recipe)
    t_max = float(recipe.validation.get("t_max", 0.0)) or None
    ev = evaluate_tests(core, params, ObsPolicy(policy), keys, t_max=t_max, progress=progress, desc="validation")
    return validation_score(ev["members"])


# --------------------------------------------------------------------------- state files


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def state_name(progress: dict) -> str:
    """The file name of the train state that resumes at ``progress``'s stage and chunk."""
    return f"state-{int(progress['stage'])}-{int(progress['chunk'])}.eqx"


def save_state(seed_dir: Path, ts, progress: dict) -> None:
    """Write the train state (every leaf of the pytree) to `state_name` of ``progress``, then
    ``progress.json`` naming it, each atomically, then delete the older state files: a kill at
    any point leaves a ``progress.json`` whose state file exists and matches it."""
    import equinox as eqx

    name = state_name(progress)
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, ts)
    _write_atomic(seed_dir / name, buf.getvalue())
    progress["state_file"] = name
    _write_atomic(seed_dir / "progress.json", dumps(progress, indent=1, default=json_default).encode())
    for old in seed_dir.glob("state-*.eqx"):
        if old.name != name:
            old.unlink()


def load_progress(seed_dir: Path) -> dict | None:
    """``progress.json`` of a seed folder, None if there is none; ValueError if it is corrupt."""
    p = seed_dir / "progress.json"
    if not p.exists():
        return None
    try:
        prog = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"corrupt training state {str(p)!r}: {err}; delete {str(seed_dir)!r} to start this seed again") from None
    if not isinstance(prog, dict) or prog.get("version") != _STATE_VERSION:
        raise CheckpointError(f"{str(p)!r} is not a recipe training state of version {_STATE_VERSION}")
    for row in prog.get("log", []):  # strict JSON wrote a validation not run at that chunk as null
        row.update({k: float("nan") for k in LOG_FLOATS if row.get(k) is None})
    return prog


def restore_state(path: Path, template):
    """The train state in ``path`` (a state file of `save_state`), read into ``template``'s
    structure (leaf shapes and dtypes checked); ValueError if it is missing, truncated or of
    another env, action coding or network."""
    import equinox as eqx

    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"missing training state {str(p)!r}; delete {str(p.parent)!r} to start this seed again")
    try:
        with open(p, "rb") as fh:
            ts = eqx.tree_deserialise_leaves(fh, template)
            extra = fh.read(1)
    except Exception as err:  # numpy raises several types for a damaged or foreign file
        raise CheckpointError(f"cannot restore {str(p)!r} into this stage's PPO state (another env, action coding or "
                         f"network, or a damaged file): {type(err).__name__}: {err}") from None  # fmt: skip
    if extra:
        raise CheckpointError(f"{str(p)!r} holds more than this stage's PPO state (another env, action coding or network)")
    return ts


def carry_over(ts_new, ts_old):
    """``ts_new`` (a fresh state of the next stage) with the previous stage's actor and critic
    parameters, their optimiser states and the running observation and reward statistics (the
    reward statistics' per-env discounted returns stay the new env's: a fresh start, and the
    stages may run different numbers of envs)."""
    a = ts_new.actor_ts.replace(params=ts_old.actor_ts.params, opt_state=ts_old.actor_ts.opt_state)
    c = ts_new.critic_ts.replace(params=ts_old.critic_ts.params, opt_state=ts_old.critic_ts.opt_state)
    out = ts_new.replace(actor_ts=a, critic_ts=c)
    if hasattr(ts_old, "obs_rms_state"):
        out = out.replace(obs_rms_state=ts_old.obs_rms_state)
    if hasattr(ts_old, "rew_rms_state"):
        old = ts_old.rew_rms_state
        out = out.replace(rew_rms_state=out.rew_rms_state.replace(mean=old.mean, var=old.var, count=old.count))
    return out


# --------------------------------------------------------------------------- the run


def check_out(out_dir: Path, recipe: Recipe) -> None:
    """Refuse an output folder that holds a run of another recipe (or settings): ValueError."""
    rec = out_dir / "recipe.json"
    if rec.exists():
        try:
            old = json.loads(rec.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise CheckpointError(f"corrupt {str(rec)!r}: {err}") from None
        if old != recipe.as_dict():
            raise CheckpointError(f"{str(out_dir)!r} holds a run of recipe {old.get('name')!r} with other settings; "
                             "choose another --out to train this one")  # fmt: skip


def run_recipe(recipe: Recipe, out_dir, seeds=None, progress: bool = True) -> dict:
    """Train ``recipe`` for ``seeds`` (default ``recipe.seeds``) into ``out_dir``, resuming any
    seed that has a training state there; returns ``{seed: summary}`` (also ``OUT/summary.json``).

    A seed's summary: the best validation score and where it was reached, the last validation,
    wall time and env steps per stage."""
    out = Path(out_dir)
    check_out(out, recipe)
    out.mkdir(parents=True, exist_ok=True)
    _write_atomic(out / "recipe.json", dumps(recipe.as_dict(), indent=1).encode())
    seeds = list(recipe.seeds if seeds is None else seeds)
    for s in seeds:
        check_int("seed", s, 0)
    summary = {}
    sfile = out / "summary.json"
    if sfile.exists():
        summary = {int(k): v for k, v in json.loads(sfile.read_text()).items()}
    for s in seeds:
        summary[s] = train_seed(recipe, out / f"seed-{s}", s, progress=progress)
        _write_atomic(sfile, dumps({str(k): v for k, v in sorted(summary.items())}, indent=1,
                                   default=json_default).encode())  # fmt: skip
    learning_curves_png(out, out / "learning_curves.png", f"{recipe.name}: every seed")
    return summary


def train_seed(recipe: Recipe, seed_dir: Path, seed: int, progress: bool = True) -> dict:
    """One seed of `run_recipe` (resumable; module docstring)."""
    from tqdm.auto import tqdm

    from .policy import from_rejax_ppo, save

    seed_dir.mkdir(parents=True, exist_ok=True)
    prog = load_progress(seed_dir)
    if prog is not None and prog.get("done"):
        return prog["summary"]
    if prog is None:
        prog = {"version": _STATE_VERSION, "seed": seed, "stage": 0, "chunk": 0, "log": [], "best": None,
                "stage_wall_s": {}, "done": False}  # fmt: skip
    total = sum(_n_chunks(st) * st.chunk_steps for st in recipe.stages)
    done_steps = sum(_n_chunks(st) * st.chunk_steps for st in recipe.stages[: prog["stage"]]) + prog["chunk"] * (
        recipe.stages[prog["stage"]].chunk_steps if prog["stage"] < len(recipe.stages) else 0)  # fmt: skip
    meta_base = {"algo": "ppo", "library": "rejax", "recipe": recipe.name, "seed": seed, "hidden": list(recipe.hidden),
                 "activation": recipe.activation}  # fmt: skip
    ts_prev = None
    steps = done_steps
    with tqdm(total=total, initial=done_steps, desc=f"{recipe.name} seed {seed}", unit="step", disable=not progress) as bar:
        for j, st in enumerate(recipe.stages):
            if j < prog["stage"]:
                continue
            env_kw = stage_env_kwargs(recipe, st)
            run = stage_run(recipe, j, seed)
            template = run.init(seed + 1000 * j)
            if prog["chunk"] > 0 or (j > 0 and ts_prev is None):
                saved = seed_dir / prog.get("state_file", state_name(prog))
                ts = restore_state(saved, template if prog["chunk"] > 0 else _previous_template(recipe, j, seed))
                if prog["chunk"] == 0:
                    ts = carry_over(template, ts)
            elif ts_prev is not None:
                ts = carry_over(template, ts_prev)
            else:
                ts = template
            meta = dict(meta_base, env_id=st.env_id, env_kwargs=jsonable(env_kw), stage=st.name, ppo=st.ppo)
            n_chunks = _n_chunks(st)
            bar.set_description(f"{recipe.name} seed {seed} {st.name}")
            for c in range(prog["chunk"], n_chunks):
                t0 = time.perf_counter()
                ts, ev = run.train(ts)
                ret = np.asarray(ev).reshape(-1)
                dt = time.perf_counter() - t0
                steps += st.chunk_steps
                row = {"stage": st.name, "chunk": c, "env_steps": steps, "chunk_s": dt,
                       "eval_return_mean": float(np.mean(ret)), "eval_return_std": float(np.std(ret)),
                       "val_score": float("nan"), "val_spec_met": float("nan"), "val_s": 0.0}  # fmt: skip
                pol = from_rejax_ppo(run.algo, ts)
                last = c == n_chunks - 1
                if last or (st.validate_every and (c + 1) % st.validate_every == 0):
                    t_val = time.perf_counter()
                    v = validate(pol, recipe)
                    row["val_s"] = time.perf_counter() - t_val
                    row["val_score"], row["val_spec_met"] = v["score"], float(np.mean(v["spec_met"]))
                    if prog["best"] is None or v["score"] > prog["best"]["score"]:
                        prog["best"] = {**v, "stage": st.name, "chunk": c, "env_steps": row["env_steps"]}
                        save(pol, seed_dir / "best", dict(meta, selected_on="validation", validation=v, chunk=c))
                prog["log"].append(row)
                save(pol, seed_dir / "checkpoint", dict(meta, chunk=c))
                if last:
                    save(pol, seed_dir / f"{st.name}-end", dict(meta, chunk=c))
                prog["stage_wall_s"][st.name] = prog["stage_wall_s"].get(st.name, 0.0) + dt
                prog.update(stage=j + 1 if last else j, chunk=0 if last else c + 1)
                save_state(seed_dir, ts, prog)
                write_csv(seed_dir / "log.csv", prog["log"])
                bar.update(st.chunk_steps)
                bar.set_postfix(ret=f"{row['eval_return_mean']:.1f}",
                                val=f"{row['val_score']:.3f}" if math.isfinite(row["val_score"]) else "-")  # fmt: skip
            ts_prev = ts
            prog["chunk"] = 0
    learning_curve_png(prog["log"], seed_dir / "learning_curve.png", f"{recipe.name}, seed {seed}")
    summary = {"best": prog["best"], "stage_wall_s": prog["stage_wall_s"], "env_steps": total,
               "last_validation": next((r for r in reversed(prog["log"]) if math.isfinite(r["val_score"])), None)}  # fmt: skip
    prog.update(done=True, summary=summary)
    _write_atomic(seed_dir / "progress.json", dumps(prog, indent=1, default=json_default).encode())
    return summary


_RUNS: dict = {}


def stage_run(recipe: Recipe, j: int, seed: int):
    """`training.ppo.build_ppo` of stage ``j`` for ``seed``, built once per process for the same
    recipe settings (`Recipe.as_dict`): a resumed or repeated run in the same process reuses its
    compiled chunk instead of compiling it again."""
    from .ppo import build_ppo

    key = (json.dumps(recipe.as_dict(), sort_keys=True, default=json_default), j, seed)
    if key not in _RUNS:
        st = recipe.stages[j]
        _RUNS[key] = build_ppo(st.env_id, stage_env_kwargs(recipe, st), st.ppo, chunk_steps=st.chunk_steps, seed=seed,
                               hidden=recipe.hidden, activation=recipe.activation,
                               fast_compile=recipe.fast_compile)  # fmt: skip
    return _RUNS[key]


def _n_chunks(st: Stage) -> int:
    return int(math.ceil(st.steps / st.chunk_steps))


def _previous_template(recipe: Recipe, j: int, seed: int):
    """A fresh train state of stage ``j - 1`` (the structure the saved state of its end has)."""
    return stage_run(recipe, j - 1, seed).init(seed + 1000 * (j - 1))


def learning_curve_png(log: list[dict], path: Path, title: str) -> Path:
    """The recipe's learning curve: evaluation return (training family) and validation score
    (chi on the validation plants) against env steps, stage boundaries marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["env_steps"] for r in log], float)
    ret = np.array([r["eval_return_mean"] for r in log], float)
    val = np.array([r["val_score"] for r in log], float)
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ax[0].plot(steps, ret, "o-", ms=3)
    ax[0].set_ylabel("evaluation return")
    m = np.isfinite(val)
    ax[1].plot(steps[m], val[m], "s-", color="C1")
    ax[1].set_ylabel("validation score (chi)")
    ax[1].set_xlabel("env steps")
    for k in range(1, len(log)):
        if log[k]["stage"] != log[k - 1]["stage"]:
            for a in ax:
                a.axvline(0.5 * (steps[k - 1] + steps[k]), color="k", ls=":", lw=0.8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def learning_curves_png(out_dir: Path, path: Path, title: str) -> Path:
    """Every seed of a run (``out_dir/seed-S/log.csv``) in one figure: evaluation return and
    validation score against env steps."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for d in sorted(Path(out_dir).glob("seed-*"), key=lambda q: int(q.name.split("-")[1])):
        if not (d / "log.csv").exists():
            continue
        rows = list(csv.DictReader(open(d / "log.csv")))
        steps = np.array([float(r["env_steps"]) for r in rows])
        ret = np.array([float(r["eval_return_mean"]) for r in rows])
        val = np.array([float(r["val_score"]) for r in rows])
        (line,) = ax[0].plot(steps, ret, lw=1.0, label=d.name)
        m = np.isfinite(val)
        ax[1].plot(steps[m], val[m], "o-", ms=3, lw=1.0, color=line.get_color())
    ax[0].set_ylabel("evaluation return")
    ax[1].set_ylabel("validation score (chi)")
    ax[1].set_xlabel("env steps")
    ax[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path

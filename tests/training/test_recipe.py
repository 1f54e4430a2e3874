"""Training recipes (`training.recipe`): a run killed at a stage boundary resumes to the result
of the uninterrupted run, bit for bit; the stage hand-over carries the networks and statistics;
bad recipes, damaged or foreign training states and other recipes' folders are refused with
the value named; the shipped recipe's identified M1 is the stored identification result."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import epcjax  # noqa: F401  (float64)

pytest.importorskip("rejax")

ROOT = Path(__file__).resolve().parents[2]

# Two short stages on M2 (fixed-step RK4: cheap to compile) with different numbers of envs, and a
# validation on one M0 plant over the first second of each Section 5.6 test.
TINY = """
name = "tiny"
seeds = [0]
hidden = [8]
fast_compile = true
[env]
action = "sigma"
integrator = "rk4"
episode_steps = 40
randomize = 1.0
[[stage]]
name = "a"
env_id = "epcjax/ClutchM2-v0"
steps = 128
chunk_steps = 64
env.plant = { V_d = 6e-4 }
ppo = { num_envs = 8, num_steps = 8, num_epochs = 1, num_minibatches = 2 }
[[stage]]
name = "b"
env_id = "epcjax/ClutchM2-v0"
steps = 32
chunk_steps = 32
ppo = { num_envs = 4, num_steps = 8, num_epochs = 1, num_minibatches = 2, learning_rate = 1e-4 }
[validation]
plants = 1
t_max = 1.0
"""


def _recipe(tmp_path, text=TINY, name="tiny.toml"):
    from training.recipe import load_recipe

    p = tmp_path / name
    p.write_text(text)
    return load_recipe(p)


def _arrays(d: Path) -> dict:
    with np.load(d / "policy.npz") as z:
        return {k: z[k] for k in z.files}


class Killed(Exception):
    pass


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An uninterrupted run, and the same recipe killed at the worst moment of a save: after the
    state of stage b's only chunk was written, before the ``progress.json`` naming it (which still
    points at the state of stage a's end); then resumed in a new call."""
    import training.recipe_run as R

    base = tmp_path_factory.mktemp("recipe")
    recipe = _recipe(base)
    full = base / "full"
    R.run_recipe(recipe, full, progress=False)

    killed = base / "killed"
    real_write = R._write_atomic
    calls = []

    def die_before_third_progress(path, data):
        if path.name == "progress.json":
            calls.append(path)
            if len(calls) == 3:  # after chunks a0, a1 and b0: b0's state is on disk, its progress is not
                raise Killed
        real_write(path, data)

    R._write_atomic = die_before_third_progress
    try:
        with pytest.raises(Killed):
            R.run_recipe(recipe, killed, progress=False)
    finally:
        R._write_atomic = real_write
    assert sorted(p.name for p in (killed / "seed-0").glob("state-*.eqx")) == ["state-1-0.eqx", "state-2-0.eqx"]
    at_kill = json.loads((killed / "seed-0" / "progress.json").read_text())
    R.run_recipe(recipe, killed, progress=False)
    return recipe, full, killed, at_kill


def test_a_run_killed_at_a_stage_boundary_resumes_to_the_uninterrupted_result(runs):
    import training.recipe_run as R

    recipe, full, killed, at_kill = runs
    # progress still at the stage boundary: the resume restores stage a's end state, hands it over
    assert (at_kill["stage"], at_kill["chunk"], at_kill["done"], at_kill["state_file"]) == (1, 0, False, "state-1-0.eqx")
    assert [p.name for p in (killed / "seed-0").glob("state-*.eqx")] == ["state-2-0.eqx"]  # older ones deleted
    for sub in ("best", "checkpoint", "a-end", "b-end"):
        a, b = _arrays(full / "seed-0" / sub), _arrays(killed / "seed-0" / sub)
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{sub}/{k}")
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("chunk_s", "val_s")} for r in rows]  # noqa: E731

    def strict(path):  # every JSON file of the run is strict JSON (no NaN, no Infinity)
        def no_nan(c):
            raise AssertionError(f"{path} is not strict JSON: {c}")

        return json.loads(path.read_text(), parse_constant=no_nan)

    log_full = strict(full / "seed-0" / "progress.json")["log"]
    log_killed = strict(killed / "seed-0" / "progress.json")["log"]
    assert strip(log_full) == strip(log_killed)
    assert [(r["stage"], r["env_steps"]) for r in log_full] == [("a", 64), ("a", 128), ("b", 160)]
    # validated at each stage's end only (validate_every = 0), and best/ is the better of the two
    val = [r["val_score"] for r in log_full]
    assert val[0] is None and np.isfinite(val[1]) and np.isfinite(val[2])  # null: not validated at that chunk
    assert np.isnan(R.load_progress(full / "seed-0")["log"][0]["val_score"])  # NaN again for the resume
    best = strict(full / "seed-0" / "best" / "policy.json")
    assert best["validation"]["score"] == max(val[1], val[2])
    assert (full / "seed-0" / "learning_curve.png").stat().st_size > 0
    assert (full / "learning_curves.png").stat().st_size > 0
    summary = strict(full / "summary.json")
    assert summary["0"]["best"]["score"] == best["validation"]["score"]


def _init(recipe, j, seed):
    from training.ppo import build_ppo
    from training.recipe import stage_env_kwargs

    st = recipe.stages[j]
    run = build_ppo(st.env_id, stage_env_kwargs(recipe, st), st.ppo, chunk_steps=st.chunk_steps, eval_episodes=0,
                    hidden=recipe.hidden, fast_compile=True)  # fmt: skip
    return run.init(seed)


def test_the_hand_over_carries_networks_optimiser_and_statistics_but_not_the_env(runs):
    """`carry_over`: stage b's state takes a's actor and critic parameters, optimiser states and
    running statistics leaf for leaf, and keeps its own env states, PRNG key and per-env
    discounted returns (4 envs, where a ran 8); stage b's policy moved from a's last by one small
    chunk of updates."""
    import jax

    from training.recipe_run import carry_over

    recipe, full, _, _ = runs
    old, new = _init(recipe, 0, 5), _init(recipe, 1, 6)
    old = old.replace(obs_rms_state=old.obs_rms_state.replace(mean=old.obs_rms_state.mean + 0.5, count=77.0),
                      rew_rms_state=old.rew_rms_state.replace(var=3.0, count=55.0))  # fmt: skip
    out = carry_over(new, old)
    eq = lambda a, b: all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(np.array_equal, a, b)))  # noqa: E731
    for part in (lambda t: t.actor_ts.params, lambda t: t.actor_ts.opt_state, lambda t: t.critic_ts.params,
                 lambda t: t.critic_ts.opt_state, lambda t: t.obs_rms_state):  # fmt: skip
        assert eq(part(out), part(old))
    assert (float(out.rew_rms_state.var), float(out.rew_rms_state.count)) == (3.0, 55.0)
    assert out.rew_rms_state.returns.shape == (4,) and old.rew_rms_state.returns.shape == (8,)
    assert eq(out.env_state, new.env_state) and eq(out.rng, new.rng)
    assert not eq(new.actor_ts.params, old.actor_ts.params)  # the check can tell them apart
    a_end, b_end = _arrays(full / "seed-0" / "a-end"), _arrays(full / "seed-0" / "b-end")
    for k in ("W0", "W1"):
        rel = np.linalg.norm(b_end[k] - a_end[k]) / np.linalg.norm(a_end[k])
        assert 0 < rel < 0.05, (k, rel)


def test_a_damaged_or_foreign_state_and_another_recipe_are_refused(runs, tmp_path):
    import training.recipe_run as R

    recipe, full, killed, _ = runs
    seed_dir = tmp_path / "seed-0"
    seed_dir.mkdir()
    template = _init(recipe, 0, 0)
    state = seed_dir / "state-0-1.eqx"
    with pytest.raises(R.CheckpointError, match=r"missing training state .*state-0-1\.eqx"):
        R.restore_state(state, template)
    good = (full / "seed-0" / "state-2-0.eqx").read_bytes()
    state.write_bytes(good[: len(good) // 2])
    with pytest.raises(R.CheckpointError, match=r"cannot restore .*state-0-1\.eqx"):
        R.restore_state(state, template)
    # the end state of stage b (4 envs) is not a state of stage a (8 envs)
    state.write_bytes(good)
    with pytest.raises(R.CheckpointError, match=r"state-0-1\.eqx"):
        R.restore_state(state, template)
    (seed_dir / "progress.json").write_text("{not json")
    with pytest.raises(R.CheckpointError, match=r"corrupt training state .*progress\.json"):
        R.load_progress(seed_dir)
    other = _recipe(tmp_path, TINY.replace("steps = 32", "steps = 64"), "other.toml")
    with pytest.raises(R.CheckpointError, match=r"holds a run of recipe 'tiny' with other settings"):
        R.run_recipe(other, full, progress=False)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (("seeds = [0]", "seeds = [-1]"), r"seeds must be a non-empty list of integers >= 0, got \[-1\]"),
        (("env_id = \"epcjax/ClutchM2-v0\"\nsteps = 128", "env_id = \"CartPole-v1\"\nsteps = 128"),
         r"env_id must be one of .* got 'CartPole-v1'"),
        (("steps = 128", "steps = 0"), r"steps must be an integer >= 1, got 0"),
        (("num_epochs = 1, num_minibatches = 2 }\n[[stage]]", "num_epochs = 1, lr = 2 }\n[[stage]]"),
         r"unknown PPO setting\(s\) \['lr'\]"),
        (("randomize = 1.0", "randomise = 1.0"), r"unknown keyword\(s\) \['randomise'\]"),
        (("randomize = 1.0", "randomize = 1.5"), r"randomize must lie in \[0, 1\], got 1.5"),
        (("plants = 1", "plants = 0"), r"validation.plants must be an integer >= 1, got 0"),
        (("t_max = 1.0", "t_max = -1.0"), r"validation.t_max must be a finite number of seconds >= 0"),
        (("V_d = 6e-4", "V_dd = 6e-4"), r"env.plant names an unknown parameter"),
        (("name = \"b\"", "name = \"a\""), r"stage names must differ"),
    ],
)
def test_a_bad_recipe_is_refused_naming_the_value(tmp_path, edit, match):
    old, new = edit
    assert old in TINY
    with pytest.raises(ValueError, match=match):
        _recipe(tmp_path, TINY.replace(old, new, 1))


def test_unknown_recipe_names_list_the_known_ones():
    from training.recipe import load_recipe, recipe_names

    assert "m0-pwm" in recipe_names()
    with pytest.raises(ValueError, match=r"unknown recipe 'm0-pmw'; known recipes: .*m0-pwm"):
        load_recipe("m0-pmw")
    with pytest.raises(ValueError, match=r"no recipe file at '/nonexistent/r.toml'"):
        load_recipe("/nonexistent/r.toml")


def test_the_shipped_overshoot_recipe_is_the_benchmarked_pilot():
    """training/recipes/m0-overshoot.toml reproduces the pilot whose 5 seeds are benchmarked in
    bench/results/rl/recipe-pilots/m0-overshoot: every setting equal but the name and the default
    seeds (the pilot ran with ``--seeds 0,1,2,3,4``, the shipped file trains those by default),
    and the pilot's recorded run (recipe.json) has those settings too."""
    from training.recipe import load_recipe

    pilot = ROOT / "bench/results/rl/recipe-pilots/m0-overshoot"
    shipped, toml = load_recipe("m0-overshoot").as_dict(), load_recipe(pilot / "recipe.toml").as_dict()
    ran = json.loads((pilot / "recipe.json").read_text())
    assert shipped["seeds"] == [0, 1, 2, 3, 4]
    for d in (shipped, toml, ran):
        d.pop("name"), d.pop("seeds")
    assert shipped == toml
    assert {k: v for k, v in ran.items() if k in shipped} == shipped
    assert shipped["env"]["w_over"] == 2.0


def test_the_shipped_recipe_trains_on_the_stored_identification_of_m1():
    """m0-pwm's first stage is M1 with the parameters `epcjax identify --task simplify` fitted
    to M0 (the stored result), to the 4 digits the recipe writes."""
    from epcjax.params import default_params, replace
    from training.recipe import load_recipe, stage_env_kwargs

    fit = json.loads((ROOT / "bench/results/analysis/identify/simplify.json").read_text())["m1"]["fit"]["parameters"]
    fitted = {p["name"]: p["fit"] for p in fit}
    recipe = load_recipe("m0-pwm")
    st = recipe.stages[0]
    assert st.model == "m1" and recipe.stages[-1].model == "m0"
    assert set(st.env["plant"]) == set(fitted)
    for k, v in fitted.items():
        assert st.env["plant"][k] == pytest.approx(v, rel=5e-4), k
    plant = stage_env_kwargs(recipe, st)["plant"]
    ref = replace(default_params("m1"), **st.env["plant"])
    assert float(plant.chamber.V_d) == float(ref.chamber.V_d) == st.env["plant"]["V_d"]
    assert recipe.env["pwm"] is True and recipe.env["action"] == "flow"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--recipe", "nope"], "argument --recipe: unknown recipe 'nope'; known recipes: "),
        (["--recipe", "m0-pwm", "--steps", "5"], "--recipe takes every setting from the recipe; drop --steps"),
        (["--recipe", "m0-pwm", "--seeds", "a"], "argument --seeds: expected comma-separated integers >= 0, got 'a'"),
        (["--seeds", "1"], "--seeds applies to --recipe; use --seed for a single run"),
    ],
)
def test_the_train_command_refuses_bad_recipe_arguments_in_one_line(tmp_path, capsys, argv, message):
    from epcjax.cli import main

    with pytest.raises(SystemExit):
        main(["train", *argv, "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("epcjax train: error: ") and message in err[0], err
    assert not (tmp_path / "out").exists()

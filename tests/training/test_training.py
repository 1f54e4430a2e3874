"""Training: PPO (rejax) smoke run with logs and checkpoints, the gradient path (BPTT through
the plant) against finite differences and against a random policy, checkpoint round trip."""

from __future__ import annotations

import csv

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epcjax  # noqa: F401  (float64)

# M2 with the fixed-step RK4 plant (cheap to compile), 40-interval episodes
M2_KW = dict(action="sigma", integrator="rk4", episode_steps=40)


# The BPTT test: 100-interval episodes of the random reference family, two 50-interval windows
APG_IT, APG_LR = 40, 3e-3


class RandomPolicy(eqx.Module):
    """Uniform actions in [-1, 1] (the baseline the training tests must beat)."""

    def __call__(self, key, obs, state):
        return jax.random.uniform(key, (1,), minval=-1.0, maxval=1.0)


def test_ppo_smoke_run_writes_csv_log_and_checkpoints(tmp_path):
    from training.policy import load
    from training.ppo import train_ppo

    res = train_ppo("epcjax/ClutchM2-v0", out_dir=tmp_path, total_timesteps=2 * 256, chunk_steps=256, seed=3, fast_compile=True,
                    env_kwargs=dict(M2_KW, length_jitter=10), eval_episodes=0, hidden=(16, 16), progress=False,
                    num_envs=8, num_steps=32, num_epochs=1, num_minibatches=2)  # fmt: skip
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    assert [int(r["env_steps"]) for r in rows] == [256, 512]
    assert all(float(r["chunk_s"]) > 0 for r in rows)
    pol, meta = load(tmp_path / "checkpoint")
    assert meta["algo"] == "ppo" and meta["seed"] == 3 and meta["library"] == "rejax"
    # the checkpoint has the requested architecture, the env's action box and rejax's running
    # observation normalisation (not the identity)
    from envs.gym_env import build

    core, _ = build("m2", **M2_KW)
    assert [w.shape for w in pol.weights] == [(core.obs_dim, 16), (16, 16), (16, 1)]
    assert pol.activation == "tanh" and pol.squash == "clip" and pol.low == (-1.0,) and pol.high == (1.0,)
    assert not np.allclose(np.asarray(pol.obs_std), 1.0) and np.all(np.isfinite(np.asarray(pol.obs_mean)))
    assert np.all(np.isfinite(np.asarray(pol.raw(np.zeros(core.obs_dim)))))
    # the checkpoint is the trained actor: it equals the policy train_ppo returned
    obs = np.linspace(-1, 1, pol.weights[0].shape[0])
    np.testing.assert_allclose(np.asarray(pol(obs)), np.asarray(res["policy"](obs)), rtol=1e-12)
    assert (tmp_path / "best" / "policy.npz").exists()


def test_the_gradient_through_one_env_step_matches_finite_differences():
    from envs.gym_env import build

    core, params = build("m2", **M2_KW)
    _, s0 = core.reset(jax.random.PRNGKey(0), params)
    key = jax.random.PRNGKey(1)

    def f(a):  # reward + the next stroke: through the plant's RK4 integration
        obs, st, r, *_ = core.transition(key, s0, jnp.array([a]), params)
        return r + 100.0 * st.y[1]

    vg = jax.jit(jax.value_and_grad(f))
    for a in (0.3, -0.4):
        h = 1e-5
        fd = (vg(a + h)[0] - vg(a - h)[0]) / (2 * h)
        g = lambda a: vg(a)[1]  # noqa: E731
        assert float(g(a)) == pytest.approx(float(fd), rel=1e-4, abs=1e-9)
        assert abs(float(fd)) > 1e-6


def test_a_short_bptt_run_beats_a_random_policy(tmp_path):
    """Margin tested: on 8 fresh episodes (keys split(PRNGKey(20_000)), which train_apg never
    sees; its own evaluation keys split(PRNGKey(10_000 + seed)) select ``best``), the
    BPTT-trained policy's mean return is higher than the random policy's by more than 20 % of
    |random|, and its selection-key return is higher than the initial policy's."""
    from envs.gym_env import build
    from training.apg import train_apg
    from training.evaluate import ObsPolicy, eval_return
    from training.policy import load

    res = train_apg("m2", out_dir=tmp_path, iterations=APG_IT, batch=8, horizon=50, episode_steps=100, lr=APG_LR,
                    hidden=(32, 32), eval_every=APG_IT, eval_episodes=8, progress=False, fast_compile=True)  # fmt: skip
    core, params = build("m2", episode_steps=100, action="sigma", integrator="rk4")
    pol, _ = load(tmp_path / "best")
    # the checkpoint is the selected policy: it reproduces best_return on train_apg's own eval keys
    sel_keys = jax.random.split(jax.random.PRNGKey(10_000), 8)
    r_sel = float(np.mean(eval_return(core, params, ObsPolicy(pol), sel_keys, fast_compile=True)))
    assert r_sel == pytest.approx(res["best_return"], rel=1e-9)
    assert res["best_return"] > res["initial_return"], res["log"]
    # held out: fresh keys for the comparison with the random policy
    keys = jax.random.split(jax.random.PRNGKey(20_000), 8)
    r_rand = float(np.mean(eval_return(core, params, RandomPolicy(), keys, fast_compile=True)))
    r_best = float(np.mean(eval_return(core, params, ObsPolicy(pol), keys, fast_compile=True)))
    print(f"held out: BPTT {r_best:.2f} vs random {r_rand:.2f}; selection keys: BPTT {r_sel:.2f}, "
          f"initial policy {res['initial_return']:.2f}")  # fmt: skip
    assert r_best > r_rand + 0.2 * abs(r_rand), (r_best, r_rand)


def test_policy_checkpoint_round_trip(tmp_path):
    from training.policy import MLPPolicy, load, save

    pol = MLPPolicy.init(jax.random.PRNGKey(0), 7, 4, hidden=(5,), squash="sigmoid", obs_mean=np.arange(7.0),
                         obs_std=np.full(7, 2.0))  # fmt: skip
    save(pol, tmp_path / "ck", {"algo": "test"})
    back, meta = load(tmp_path / "ck" / "policy.json")
    x = np.random.default_rng(0).normal(size=(3, 7))
    np.testing.assert_array_equal(np.asarray(jax.vmap(back)(x)), np.asarray(jax.vmap(pol)(x)))
    assert meta["algo"] == "test" and back.squash == "sigmoid"
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load(tmp_path / "missing")


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(iterations=-1), r"iterations must be an integer >= 0, got -1"),
        (dict(batch=0), r"batch must be an integer >= 1, got 0"),
        (dict(batch=-4), r"batch must be an integer >= 1"),
        (dict(horizon=0), r"horizon must be an integer >= 1, got 0"),
        (dict(horizon=-50), r"horizon must be an integer >= 1"),
        (dict(horizon=2.5), r"horizon must be an integer >= 1, got 2.5"),
        (dict(episode_steps=0), r"episode_steps must be an integer >= 1"),
        (dict(eval_every=0), r"eval_every must be an integer >= 1, got 0"),
        (dict(eval_every=-1), r"eval_every must be an integer >= 1"),
        (dict(eval_episodes=0), r"eval_episodes must be an integer >= 1, got 0"),
        (dict(lr=0.0), r"lr must be a finite number > 0, got 0.0"),
        (dict(lr=-1e-3), r"lr must be a finite number > 0"),
        (dict(lr=float("nan")), r"lr must be a finite number > 0"),
        (dict(clip=0.0), r"clip must be a finite number > 0"),
        (dict(w_du=-0.1), r"w_du must be a finite number >= 0"),
        (dict(episode_steps=100, horizon=30), r"episode_steps \(100\) must be a multiple of horizon \(30\)"),
        (dict(w_band=-1.0), r"w_band must be a finite number >= 0, got -1.0"),
        (dict(band=0.0), r"band must be a finite number > 0, got 0.0"),
        (dict(band_settle=float("inf")), r"band_settle must be a finite number > 0"),
    ],
)
def test_train_apg_rejects_bad_arguments_before_compiling(kw, match):
    from training.apg import train_apg

    with pytest.raises(ValueError, match=match):
        train_apg("m2", progress=False, **kw)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(total_timesteps=0), r"total_timesteps must be an integer >= 1, got 0"),
        (dict(total_timesteps=-256), r"total_timesteps must be an integer >= 1"),
        (dict(num_envs=0), r"num_envs must be an integer >= 1, got 0"),
        (dict(num_steps=0), r"num_steps must be an integer >= 1, got 0"),
        (dict(num_steps=-8), r"num_steps must be an integer >= 1"),
        (dict(chunk_steps=0), r"chunk_steps must be an integer >= 1, got 0"),
        (dict(chunk_steps=-256), r"chunk_steps must be an integer >= 1"),
        (dict(eval_episodes=-1), r"eval_episodes must be an integer >= 0, got -1"),
    ],
)
def test_train_ppo_rejects_bad_arguments_before_compiling(kw, match):
    from training.ppo import train_ppo

    with pytest.raises(ValueError, match=match):
        train_ppo("epcjax/ClutchM2-v0", progress=False, **kw)


def test_band_cost_is_the_settled_band_excess():
    """`training.apg.band_cost` on the step test (jumps at 0.5, 2.5, 4.5, 6.5 s): zero inside the
    band, zero within the settling time after a jump whatever the error, the squared excess
    over the band elsewhere (before a jump too: anticipating it costs), growing with the error."""
    from epcjax.control.base import X100
    from epcjax.control.sequences import step_test
    from training.apg import BAND, BAND_SETTLE, band_cost

    ref = step_test()
    cost = jax.jit(jax.vmap(band_cost, in_axes=(None, 0, 0)))
    t = jnp.array([0.45, 0.45, 0.45, 0.5 + 0.5 * BAND_SETTLE, 0.5 + 1.1 * BAND_SETTLE, 2.49, 2.49])
    x = X100 * jnp.array([0.03, 0.06, 0.20, 0.0, 0.90, 1.0, 0.80])
    c = np.asarray(cost(ref, t, x))
    expect = [0.0, (0.06 - BAND) ** 2, (0.20 - BAND) ** 2, 0.0, (0.10 - BAND) ** 2, 0.0, (0.20 - BAND) ** 2]
    np.testing.assert_allclose(c, expect, rtol=1e-9, atol=1e-15)
    # the first settle seconds of an episode are exempt (the piston starts from rest anywhere)
    assert float(band_cost(ref, 0.5 * BAND_SETTLE, 0.5 * X100)) == 0.0


@pytest.mark.parametrize(
    "argv, match",
    [(["--pulse", "SMC3"], "NAME=FRACTION"), (["--pulse", "SMC3=x"], "NAME=FRACTION"), (["--pulse", "=0.1"], "NAME=FRACTION")],
)
def test_benchmark_policies_rejects_malformed_pulse_arguments(argv, match):
    from epcjax.cli import main

    with pytest.raises(SystemExit, match=match):
        main(["benchmark-policies", "--no-progress", *argv])


@pytest.mark.parametrize("pulses, match", [([("PPO", 0.01)], "not among"), ([("SMC3", 0.0)], r"\(0, 1\]"),
                                           ([("SMC3", 1.5)], r"\(0, 1\]")])  # fmt: skip
def test_run_benchmark_rejects_bad_pulse_rows_before_evaluating(pulses, match):
    from training.benchmark import run_benchmark

    with pytest.raises(ValueError, match=match):
        run_benchmark({}, pulses=pulses, progress=False)


@pytest.mark.parametrize("argv, match", [(["--model", "m2", "--pulse-fraction", "0.1"], "M2 has no valve pulses"),
                                         (["--pulse-fraction", "1.5"], r"pulse_fraction must lie in \[0, 1\]")])  # fmt: skip
def test_evaluate_rejects_a_bad_pulse_fraction_before_running(argv, match):
    from pathlib import Path

    from epcjax.cli import main

    ckpt = Path(__file__).parents[2] / "bench/results/rl/apg-m2-residual-gain/best"
    with pytest.raises(SystemExit, match=match):
        main(["evaluate", str(ckpt), "--no-progress", *argv])

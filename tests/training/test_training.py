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

    res = train_ppo("epcjax/ClutchM2-v0", out_dir=tmp_path, total_timesteps=2 * 256, chunk_steps=256, seed=3,
                    env_kwargs=dict(M2_KW, length_jitter=10), eval_episodes=0, hidden=(16, 16), progress=False,
                    num_envs=8, num_steps=32, num_epochs=1, num_minibatches=2)  # fmt: skip
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    assert [int(r["env_steps"]) for r in rows] == [256, 512]
    assert all(float(r["chunk_s"]) > 0 for r in rows)
    pol, meta = load(tmp_path / "checkpoint")
    assert meta["algo"] == "ppo" and meta["seed"] == 3 and meta["library"] == "rejax"
    a = np.asarray(pol(np.zeros(pol.weights[0].shape[0])))
    assert a.shape == (1,) and -1 <= a[0] <= 1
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
    """Margin tested: the BPTT-trained policy's mean return over 8 held-out episodes is higher
    than the random policy's by more than 20 % of |random| (and than the initial policy's)."""
    from envs.gym_env import build
    from training.apg import train_apg
    from training.evaluate import ObsPolicy, eval_return
    from training.policy import load

    res = train_apg("m2", out_dir=tmp_path, iterations=APG_IT, batch=8, horizon=50, episode_steps=100, lr=APG_LR,
                    hidden=(32, 32), eval_every=APG_IT, eval_episodes=8, progress=False)  # fmt: skip
    core, params = build("m2", episode_steps=100, action="sigma", integrator="rk4")
    keys = jax.random.split(jax.random.PRNGKey(10_000), 8)
    r_rand = float(np.mean(eval_return(core, params, RandomPolicy(), keys)))
    pol, _ = load(tmp_path / "best")
    r_best = float(np.mean(eval_return(core, params, ObsPolicy(pol), keys)))  # the checkpoint, same keys
    assert r_best == pytest.approx(res["best_return"], rel=1e-9)
    print(f"BPTT {r_best:.2f} vs random {r_rand:.2f} (initial policy {res['initial_return']:.2f})")
    assert r_best > r_rand + 0.2 * abs(r_rand), (r_best, r_rand)
    assert res["best_return"] > res["initial_return"], res["log"]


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

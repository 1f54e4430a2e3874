"""The residual policy (SMC + learned correction): it starts exactly at the SMC, its gradients
are finite where the SMC's exhaust limit vanishes, the causal mask hides the preview, a short
BPTT run trains it, and its checkpoint rebuilds the same policy."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epcjax  # noqa: F401  (float64)

M2_KW = dict(action="sigma", integrator="rk4", episode_steps=40)


@pytest.fixture(scope="module")
def env():
    from envs.gym_env import build

    return build("m2", **M2_KW)


def _mlp(core, key=1, zero=True):
    from training import residual as R
    from training.policy import MLPPolicy

    m = MLPPolicy.init(jax.random.PRNGKey(key), core.obs_dim, core.action_dim, hidden=(8,), squash="tanh")
    if zero:
        return R.zero_output(m)
    # a large correction of positive sign (more stroke / fill): it changes the SMC's actions at rest
    return eqx.tree_at(lambda p: (p.weights[-1], p.biases[-1]), m, (m.weights[-1] * 100.0, m.biases[-1] + 3.0))


def _rollout(core, params, policy, n=20, seed=0):
    from envs.gym_env import TEST_STEPS

    # the step test 5 intervals before its first step (0 -> 100 % at 0.5 s), the plant at rest
    params = params.replace(ref_mode="step", max_steps=TEST_STEPS["step"])
    obs, st = core.reset(jax.random.PRNGKey(seed), params)
    st = eqx.tree_at(lambda s: s.k, st, jnp.asarray(95, st.k.dtype))
    acts = []
    for k in range(n):
        a = policy(None, obs, st)
        acts.append(np.asarray(a))
        obs, st, *_ = core.transition(jax.random.PRNGKey(100 + k), st, a, params)
    return np.stack(acts)


@pytest.mark.parametrize("mode", ["action", "reference"])
def test_zero_correction_is_the_smc(env, mode):
    from training import residual as R
    from training.baselines import smc_policy

    core, params = env
    res = R.make(core, params, _mlp(core), mode=mode)
    a_res = _rollout(core, params, res)
    a_smc = _rollout(core, params, smc_policy(core, params, name="SMC3"))
    assert np.abs(a_smc).max() > 0.1  # the SMC acts on this episode
    np.testing.assert_array_equal(a_res, a_smc)
    # a nonzero correction changes the actions
    assert np.abs(_rollout(core, params, R.make(core, params, _mlp(core, zero=False), mode=mode)) - a_smc).max() > 1e-3


def test_gradients_are_finite_at_ambient_chamber_pressure(env):
    """At p_ch = p_amb the exhaust limit sigma_min is 0: the SMC's action encoding divided by it
    in an unselected branch, which put NaN into every BPTT gradient (regression)."""
    from training import residual as R

    core, params = env
    obs, st = core.reset(jax.random.PRNGKey(3), params)
    st = eqx.tree_at(lambda s: s.y, st, st.y.at[0].set(1e5).at[1:3].set(0.0))  # rest at p_amb
    st = eqx.tree_at(lambda s: s.meas, st, st.meas.at[1].set(1e5))
    mlp = _mlp(core)

    def loss(m):
        pol = R.make(core, params, m, mode="action")
        o, s = obs, st
        total = 0.0
        for k in range(3):
            a = pol(None, o, s)
            o, s, r, *_ = core.transition(jax.random.PRNGKey(k), s, a, params)
            total = total - r
        return total

    g = jax.grad(loss)(mlp)
    assert all(bool(np.all(np.isfinite(np.asarray(w)))) for w in g.weights + g.biases)
    assert max(float(jnp.abs(w).max()) for w in g.weights) > 0


def test_causal_correction_ignores_the_future_reference(env):
    from training import residual as R

    core, params = env
    res = R.make(core, params, _mlp(core, zero=False), mode="reference", causal=True)
    names = core.obs_names()
    i0 = names.index("ref_0")
    obs = jnp.linspace(-0.5, 0.5, core.obs_dim)
    changed = obs.at[i0 + 1 : i0 + core.n_preview].add(0.3)
    assert core.n_preview > 1
    np.testing.assert_array_equal(np.asarray(res.correction(obs)), np.asarray(res.correction(changed)))
    seeing = R.make(core, params, res.mlp, mode="reference", causal=False)
    assert float(jnp.abs(seeing.correction(obs) - seeing.correction(changed)).max()) > 0


def test_residual_bptt_run_and_checkpoint(env, tmp_path):
    from training import residual as R
    from training.apg import train_apg
    from training.policy import load

    r = train_apg("m2", out_dir=tmp_path, iterations=12, batch=8, horizon=20, episode_steps=40, lr=3e-3, eval_every=6,
                  eval_episodes=4, progress=False, env_kwargs=dict(action="sigma", integrator="rk4"), residual="SMC3",
                  residual_mode="reference", residual_scale=0.3, w_residual=0.05)  # fmt: skip
    assert r["skipped_updates"] == 0  # no NaN gradient
    assert r["best_return"] >= r["initial_return"]  # the best policy is kept (the start is the SMC)
    mlp, meta = load(tmp_path / "checkpoint")
    assert meta["residual"] == "SMC3" and meta["residual_mode"] == "reference" and meta["residual_scale"] == 0.3
    core, params = env
    rebuilt = R.wrap(core, params, mlp, meta)
    trained = r["policy"]
    obs, st = core.reset(jax.random.PRNGKey(5), params)
    np.testing.assert_allclose(np.asarray(rebuilt(None, obs, st)), np.asarray(trained(None, obs, st)), rtol=1e-12)
    with pytest.raises(ValueError, match="residual mode"):
        R.make(core, params, mlp, mode="feedforward")
    with pytest.raises(ValueError, match="residual scale"):
        R.make(core, params, mlp, scale=0.0)

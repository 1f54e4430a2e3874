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


def _reset(core):
    """The jitted reset of ``core`` (cached for the process): an eager reset dispatches op by op
    and costs ~9 s here."""
    from envs.gym_env import compiled

    return compiled(core, batched=False)[0]


def _mlp(core, key=1, zero=True, sign=1.0, n_out=1):
    from training import residual as R
    from training.policy import MLPPolicy

    m = MLPPolicy.init(jax.random.PRNGKey(key), core.obs_dim, n_out, hidden=(8,), squash="tanh")
    if zero:
        return R.zero_output(m)
    # a large correction of the given sign (+: more stroke / fill)
    return eqx.tree_at(lambda p: (p.weights[-1], p.biases[-1]), m, (m.weights[-1] * 100.0, m.biases[-1] + 3.0 * sign))


def _rollout(core, params, policy, n=20, seed=0, test="step"):
    from envs.gym_env import TEST_STEPS

    # "step": the step test 5 intervals before its first step (0 -> 100 % at 0.5 s), the plant at
    # rest; "engagement": its start, the plant at rest at the reference (100 %)
    params = params.replace(ref_mode=test, max_steps=TEST_STEPS[test])
    obs, st = _reset(core)(jax.random.PRNGKey(seed), params)
    if test == "step":
        st = eqx.tree_at(lambda s: s.k, st, jnp.asarray(95, st.k.dtype))
    acts = []
    for k in range(n):
        a, obs, st = _step(core, policy, obs, st, jax.random.PRNGKey(100 + k), params)
        acts.append(np.asarray(a))
    return np.stack(acts)


@eqx.filter_jit
def _step(core, policy, obs, st, key, params):
    a = policy(None, obs, st)
    obs, st, *_ = core.transition(key, st, a, params)
    return a, obs, st


@pytest.mark.parametrize("mode", ["action", "reference", "gain", "gain-gate"])
def test_zero_correction_is_the_smc(env, mode):
    from training import residual as R
    from training.baselines import smc_policy

    core, params = env
    n_out = R.N_OUTPUTS[mode]
    res = R.make(core, params, _mlp(core, n_out=n_out), mode=mode)
    a_res = _rollout(core, params, res)
    a_smc = _rollout(core, params, smc_policy(core, params, name="SMC3"))
    assert np.abs(a_smc).max() > 0.1  # the SMC acts on this episode
    np.testing.assert_array_equal(a_res, a_smc)
    # a nonzero correction changes the actions
    big = R.make(core, params, _mlp(core, zero=False, sign=-1.0 if mode.startswith("gain") else 1.0, n_out=n_out),
                 mode=mode)  # fmt: skip
    if mode == "gain-gate":
        # a nonzero correction (gain and gate) changes the actions on the engagement test ...
        a_eng = _rollout(core, params, smc_policy(core, params, name="SMC3"), n=5, test="engagement")
        assert np.abs(_rollout(core, params, big, n=5, test="engagement") - a_eng).max() > 1e-3
        # ... and a gate saturated at -1 (no gain change) switches the SMC off: no command at all
        z = _mlp(core, n_out=2)
        off = R.make(core, params, eqx.tree_at(lambda p: p.biases[-1], z, jnp.array([0.0, -20.0])), mode=mode)
        assert np.abs(_rollout(core, params, off)).max() < 1e-12
        with pytest.raises(ValueError, match="2 outputs"):
            R.make(core, params, _mlp(core), mode=mode)
    elif mode == "gain":
        # a zero reference stays zero: before the step (x_ref = 0) the actions are the SMC's ...
        np.testing.assert_array_equal(_rollout(core, params, big)[:5], a_smc[:5])
        # ... and at 100 % a reference scaled down by the correction exhausts the chamber
        a_eng = _rollout(core, params, smc_policy(core, params, name="SMC3"), n=5, test="engagement")
        assert np.abs(_rollout(core, params, big, n=5, test="engagement") - a_eng).max() > 1e-3
    else:
        assert np.abs(_rollout(core, params, big) - a_smc).max() > 1e-3


def test_gradients_are_finite_at_ambient_chamber_pressure(env):
    """At p_ch = p_amb the exhaust limit sigma_min is 0: the SMC's action encoding divided by it
    in an unselected branch, which put NaN into every BPTT gradient (regression)."""
    from training import residual as R

    core, params = env
    obs, st = _reset(core)(jax.random.PRNGKey(3), params)
    st = eqx.tree_at(lambda s: s.y, st, st.y.at[0].set(1e5).at[1:3].set(0.0))  # rest at p_amb
    st = eqx.tree_at(lambda s: s.meas, st, st.meas.at[1].set(1e5))
    mlp = _mlp(core)

    def loss(m):
        pol = R.make(core, params, m, mode="action")

        def body(c, k):
            o, s = c
            o, s, r, *_ = core.transition(k, s, pol(None, o, s), params)
            return (o, s), -r

        _, costs = jax.lax.scan(body, (obs, st), jax.random.split(jax.random.PRNGKey(0), 3))  # one step compiled
        return jnp.sum(costs)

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
    # preview_keep=2: the first two samples are seen, the later ones are not
    two = R.make(core, params, res.mlp, mode="reference", preview_keep=2)
    later = obs.at[i0 + 2 : i0 + core.n_preview].add(0.3)
    np.testing.assert_array_equal(np.asarray(two.correction(obs)), np.asarray(two.correction(later)))
    second = obs.at[i0 + 1].add(0.3)
    assert float(jnp.abs(two.correction(obs) - two.correction(second)).max()) > 0
    with pytest.raises(ValueError, match="preview_keep"):
        R.make(core, params, res.mlp, preview_keep=core.n_preview + 1)


def test_residual_bptt_run_moves_the_weights_and_checkpoints(env, tmp_path):
    """A 12-iteration residual BPTT run on M2 (SMC3 base): no NaN gradient, the correction's
    weights leave zero, and the checkpoint rebuilds the trained policy bit for bit."""
    from training import residual as R
    from training.apg import train_apg
    from training.policy import load

    r = train_apg("m2", out_dir=tmp_path, iterations=12, batch=8, horizon=20, episode_steps=40, lr=3e-3, eval_every=6,
                  eval_episodes=4, progress=False, env_kwargs=dict(action="sigma", integrator="rk4"), residual="SMC3",
                  residual_mode="reference", residual_scale=0.3, w_residual=0.05, fast_compile=True)  # fmt: skip
    assert r["skipped_updates"] == 0  # no NaN gradient
    # the updates moved the correction away from its exact zero start (finite gradients reach
    # the residual's weights). This run does NOT show training: its SMC3 base already tracks the
    # evaluation references (eval return -1.4e-15 at the start), and over 12 iterations the
    # evaluation return went -1.4e-15 -> -0.049 -> -1.4e-15 and the window loss stayed noise
    # (3e-17 .. 0.07), so no "objective improved" assertion can be honest here; the improvement
    # of a short BPTT run is tested on the plain policy in test_training.py.
    assert float(jnp.abs(r["policy"].mlp.weights[-1]).max()) > 0
    mlp, meta = load(tmp_path / "checkpoint")
    assert meta["residual"] == "SMC3" and meta["residual_mode"] == "reference" and meta["residual_scale"] == 0.3
    core, params = env
    rebuilt = R.wrap(core, params, mlp, meta)
    trained = r["policy"]
    obs, st = _reset(core)(jax.random.PRNGKey(5), params)
    np.testing.assert_allclose(np.asarray(rebuilt(None, obs, st)), np.asarray(trained(None, obs, st)), rtol=1e-12)
    with pytest.raises(ValueError, match="residual mode"):
        R.make(core, params, mlp, mode="feedforward")
    with pytest.raises(ValueError, match="residual scale"):
        R.make(core, params, mlp, scale=0.0)

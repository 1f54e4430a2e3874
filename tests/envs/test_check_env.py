"""`gymnasium.utils.env_checker.check_env` on all three ids (M0 compiles its step, and its pure
transition for the held-state check, here)."""

from __future__ import annotations

import equinox as eqx
import gymnasium
import jax
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env


def test_check_env_m2(m2_env):
    check_env(m2_env, skip_render_check=False)


def test_check_env_m1(m1_env):
    check_env(m1_env)


@pytest.mark.slow
def test_check_env_m0_and_one_step_of_physics():
    env = gymnasium.make("epcjax/ClutchM0-v0", action="discrete", episode_steps=5).unwrapped
    assert env.action_space.n == 7
    check_env(env)
    obs, _ = env.reset(seed=3)
    obs, r, te, tr, info = env.step(3)  # combination 3 of Fig. 5.8: both load valves open for 5 ms
    assert not info["failure"]
    assert info["actuations"] == 2 and info["air_kg"] > 0
    assert env.core.integrator_kind == "split"  # the M0 default (epcjax.solvers._waveform)
    # a plant the split scheme cannot integrate: reported (info["failure"]), the episode
    # truncated, the state held at its previous value bit for bit (the observation and reward are
    # cleaned by design, so their finiteness proves nothing and is not asserted). The gym step
    # auto-resets on the truncation (env.state is then the next episode's), so the held state
    # itself is read from the pure transition (`ClutchCore.transition`, one more compilation).
    # Mutation run (scratch copy of the package): the hold removed in `ClutchCore.transition`
    # (``y1 = jnp.where(failure, state.y, y1)`` deleted, the split scheme's raw output kept). That
    # output is finite, not NaN: x_pst comes back bit-equal and p_ch one ulp off
    # (293939.73505320476 vs 293939.7350532047), which alone fails the info check below, but only
    # by that ulp; the valve states move (i_sl +0.58 A, i_bl +0.49 A, v_bl -0.023 m/s), and with
    # the info checks deleted from a scratch copy of this test the held-state comparison still
    # fails on 11 of the 20 entries of y. Unmutated the test passes.
    before = env.state
    bad = eqx.tree_at(lambda s: s.plant.chamber.V_d, before, np.nan)
    env._state = bad
    obs, r, te, tr, info = env.step(3)
    assert tr and not te and info["failure"]
    y_bad = np.asarray(bad.y)
    assert info["x_pst"] == float(y_bad[15]) and info["p_ch"] == float(y_bad[13])  # M0: x_pst, p_ch
    assert info["episode_length"] == int(bad.k) + 1 and info["air_kg"] == 0.0
    _, held, _, te, tr, info = jax.jit(env.core.transition)(jax.random.PRNGKey(0), bad, np.asarray(3, np.int32),
                                                            env.params)  # fmt: skip
    assert bool(tr) and not bool(te) and bool(info["failure"]) and bool(held.failed)
    np.testing.assert_array_equal(np.asarray(held.y), y_bad)  # valves, chamber, piston and meters


def test_render_rgb_array_shows_the_recent_trajectory(m2_env):
    env = m2_env
    env.reset(seed=1)
    for k in range(6):
        env.step(np.array([0.8 if k < 3 else -0.5], np.float32))
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.shape[0] > 100 and img.shape[1] > 100
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 10  # lines and labels, not a blank canvas

"""PPO keeps a time limit apart from a termination: the GAE target of a truncated transition
bootstraps from the value of the episode's last observation, that of a terminated one does not
(closed-form numbers), the collected trajectories carry the flags and final values, and the
gymnax adapter hands both flags over."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epcjax  # noqa: F401  (float64)

# M2 with the fixed-step RK4 plant (cheap to compile), 3-interval episodes, no length jitter
KW = dict(action="sigma", integrator="rk4", episode_steps=3, length_jitter=0)


@pytest.fixture(scope="module")
def gymnax_env():
    from envs.gymnax_adapter import make_gymnax

    return make_gymnax("epcjax/ClutchM2-v0", **KW)


def _algos(env, params, **kw):
    from rejax import PPO

    from training.timelimit_ppo import TimeLimitPPO

    cfg = dict(env=env, env_params=params, agent_kwargs={"hidden_layer_sizes": (8,)}, **kw)
    return TimeLimitPPO.create(**cfg), PPO.create(**cfg)


def test_gae_target_of_a_truncated_transition_bootstraps_and_of_a_terminated_one_does_not(gymnax_env):
    """Three steps, three envs, gamma = lambda = 0.5; rewards 1, 2, 3, values 10, 20, 30, the
    value after the last step 40. Env 0 is truncated after step 1 with V(final obs) = 8, env 1
    terminated there, env 2 runs on. By hand (delta_t = r_t + gamma V_after - V_t, A_t = delta_t
    + gamma lambda A_{t+1} within an episode):

    * env 0: A = (1 + 5 - 10 + 0.25 A_1, 2 + 0.5*8 - 20, 3 + 20 - 30) = (-2.5, -14, -7);
    * env 1: A_1 = 2 - 20 = -18, A_0 = 1 - 4.5 = -3.5;
    * env 2: A_1 = 2 + 15 - 20 + 0.25 (-7) = -4.75, A_0 = 1 + 0.25 (-4.75) = -0.1875;

    targets = A + V. rejax's PPO treats env 0's end as terminal (env 1's numbers)."""
    from rejax.algos.ppo import Trajectory

    from training.timelimit_ppo import Transition

    new, old = _algos(*gymnax_env, gamma=0.5, gae_lambda=0.5)
    col = lambda *v: jnp.tile(jnp.asarray(v, float)[:, None], (1, 3))  # noqa: E731  (T=3 steps x 3 envs)
    done = jnp.array([[0, 0, 0], [1, 1, 0], [0, 0, 0]], bool)
    truncated = jnp.array([[0, 0, 0], [1, 0, 0], [0, 0, 0]], bool)
    final_value = jnp.where(done, 8.0, 99.0)  # 99: never used (no episode end there)
    common = dict(obs=col(0, 0, 0), action=col(0, 0, 0), log_prob=col(0, 0, 0), reward=col(1, 2, 3),
                  value=col(10, 20, 30), done=done)  # fmt: skip
    last_val = jnp.full(3, 40.0)
    adv, target = new.calculate_gae(Transition(**common, truncated=truncated, final_value=final_value), last_val)
    expected_adv = np.array([[-2.5, -3.5, -0.1875], [-14.0, -18.0, -4.75], [-7.0, -7.0, -7.0]])
    np.testing.assert_allclose(adv, expected_adv, rtol=0, atol=1e-12)
    np.testing.assert_allclose(target, expected_adv + np.array([[10.0], [20.0], [30.0]]), rtol=0, atol=1e-12)
    assert float(target[1, 0]) == 6.0 and float(target[1, 1]) == 2.0  # r + gamma V(final) vs r
    _, old_target = old.calculate_gae(Trajectory(**common), last_val)
    np.testing.assert_allclose(old_target[:, 0], old_target[:, 1], atol=1e-12)  # truncation = termination
    assert float(target[1, 0] - old_target[1, 0]) == 0.5 * 8.0  # the bias the old target carries: gamma V(final)


def test_collected_trajectories_carry_the_truncation_and_the_final_value(gymnax_env):
    """Episodes of exactly 3 steps: ``done`` and ``truncated`` at steps 2 and 5 of 7; where no
    episode ends, the final observation is the next observation, so ``final_value[t]`` equals
    the next step's ``value`` (same critic, same observation normalisation); at an end it is the
    value of another observation than the reset one."""
    from envs.jit import jit

    new, _ = _algos(*gymnax_env, num_envs=2, num_steps=7, num_minibatches=2, normalize_observations=True,
                    normalize_rewards=False)  # fmt: skip
    ts = jit(new.init_state, fast_compile=True)(jax.random.PRNGKey(0))  # eager: 4x slower here
    # rejax starts its running statistics in float32; JAX runs in float64 here (as train_ppo does)
    ts = ts.replace(obs_rms_state=jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), ts.obs_rms_state))
    _, tr = jit(new.collect_trajectories, fast_compile=True)(ts)
    ends = np.zeros((7, 2), bool)
    ends[[2, 5]] = True
    np.testing.assert_array_equal(tr.done, ends)
    np.testing.assert_array_equal(tr.truncated, ends)
    fv, v = np.asarray(tr.final_value), np.asarray(tr.value)
    live = ~ends[:-1]
    np.testing.assert_allclose(fv[:-1][live], v[1:][live], rtol=1e-10, atol=1e-12)
    assert np.all(np.abs(fv[:-1][~live] - v[1:][~live]) > 1e-6)


class FlagCore:
    """A stand-in for `ClutchCore` (the adapter's contract without a plant solve): its step
    returns ``terminated``, ``truncated`` = the action's two entries."""

    model = "m2"

    def step(self, key, state, action, params):
        te, tr = action[0] > 0, action[1] > 0
        info = dict(final_obs=jnp.full(3, 7.0), done=te | tr)
        return jnp.zeros(3), state, 1.0, te, tr, info


def test_the_adapter_passes_terminated_and_truncated_separately(gymnax_env):
    from envs.gymnax_adapter import GymnaxClutch

    env = GymnaxClutch(FlagCore(), gymnax_env[1])
    for te in (False, True):
        for tr in (False, True):
            obs, _, reward, done, info = env.step(None, 0, jnp.array([float(te), float(tr)]))
            assert bool(done) == (te or tr)  # gymnax's single flag
            assert (bool(info["terminated"]), bool(info["truncated"])) == (te, tr)  # ... and both apart
            np.testing.assert_array_equal(info["final_obs"], 7.0)  # the last observation is kept

"""The SMC baselines as env policies (`training.baselines`): the observer-based SMC (SMC4's
structure) driving the M2 env reproduces the closed loop of `epcjax.control.loop` with the same
high-gain observer, and reads only the sensors."""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np
import pytest

import epcjax  # noqa: F401  (float64)


@pytest.fixture(scope="module")
def m2_observer():
    from envs.gym_env import build
    from epcjax.control.sequences import N_SEGMENTS, Reference
    from training.baselines import smc_observer_policy

    # rest at 5 mm, a 3 mm step up at 10 ms (the shape of tests/envs' short_ref)
    t = [0.0, 0.01] + [1.1 + i for i in range(N_SEGMENTS - 2)]
    ref = Reference(np.asarray(t), np.asarray([5e-3] + [8e-3] * (N_SEGMENTS - 1)), np.zeros(N_SEGMENTS), horizon=0.1)
    core, params = build("m2", action="sigma", reference=ref, episode_steps=20)
    params = params.replace(noise=0.0)
    return core, params, ref, smc_observer_policy(core, params, name="SMC")


def test_observer_smc_in_the_env_reproduces_the_closed_loop(m2_observer):
    """The env rollout of the policy against `epcjax.control.loop.simulate` of the SMC loop with
    its estimator replaced by the same `HighGainObserver` (noise-free sensors in both)."""
    from epcjax.control.benchmark import make_loop
    from epcjax.control.loop import simulate
    from epcjax.control.observer import HighGainObserver
    from training.evaluate import rollout

    core, params, ref, pol = m2_observer
    logs = rollout(core, params, pol, jax.random.PRNGKey(0), 20, progress=False)
    x_env = np.asarray(logs["x_pst"])
    loop = eqx.tree_at(lambda lp: lp.estimator, make_loop("SMC"), HighGainObserver.design(Ts=5e-3))
    res = simulate(loop, ref, t1=0.1, progress=False)
    t, x = res.columns["t"], res.columns["x_pst"]
    x_loop = np.interp(5e-3 * np.arange(1, 20), t, x)  # the loop's last saved point is t = 99 ms
    assert np.ptp(x_env) > 2e-3  # the step moves the piston 3 mm
    np.testing.assert_allclose(x_env[:-1], x_loop, atol=2e-7)  # m
    # the observer is what the loop's SMC sees: without it (true state) the trajectory differs
    x_true = np.interp(5e-3 * np.arange(1, 20), *(lambda r: (r.columns["t"], r.columns["x_pst"]))(
        simulate(make_loop("SMC"), ref, t1=0.1, progress=False)))  # fmt: skip
    assert np.max(np.abs(x_true - x_loop)) > 1e-5


def test_observer_smc_reads_the_sensors_not_the_plant_state(m2_observer):
    """The action changes with the measured stroke and not with the true plant state."""
    from envs.gym_env import compiled

    core, params, _, pol = m2_observer
    obs, state = compiled(core, batched=False)[0](jax.random.PRNGKey(0), params)
    mem = pol.init_memory(obs, state)
    act = jax.jit(lambda s, m: pol.act(None, obs, s, m)[0])
    a0 = np.asarray(act(state, mem))
    moved_plant = eqx.tree_at(lambda s: s.y, state, state.y * 1.1 + 1e-3)
    np.testing.assert_array_equal(np.asarray(act(moved_plant, mem)), a0)
    moved_sensor = eqx.tree_at(lambda s: s.meas, state, state.meas.at[0].add(2e-3))
    assert abs(float(np.asarray(act(moved_sensor, mem))[0] - a0[0])) > 1e-3
    # the memory carries the observer: at rest its estimate stays [x, 0, 0]; a reading 2 mm higher
    # moves the estimated stroke towards it with a positive velocity
    _, mem_rest = pol.act(None, obs, state, mem)
    np.testing.assert_allclose(np.asarray(mem_rest["xhat"]), np.asarray(mem["xhat"]), atol=1e-12)
    _, mem_up = pol.act(None, obs, moved_sensor, mem)
    x0, (x1, v1, _) = float(mem["xhat"][0]), np.asarray(mem_up["xhat"])
    assert x0 < x1 <= x0 + 2e-3 + 1e-9 and v1 > 0

"""The closed loop is a pure function: jit, vmap (the batch equals single runs), metering,
the PWM schedule of a valve command."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from epcjax.control.loop import ValveCommand, simulate


def test_vmapped_batch_equals_single_run(smc_step_m2, short_step):
    """The vmapped fixture's first member (simplified SMC) equals a plain jitted run of the same
    loop (benchmark.make_loop("SMC"), compiled once and shared with the CLI test)."""
    from epcjax.control.benchmark import make_loop

    single = simulate(make_loop("SMC"), short_step, progress=False, max_chunk=100)
    batch = smc_step_m2["simple"]
    assert np.allclose(single.columns["x_pst"], batch.columns["x_pst"], rtol=0, atol=1e-12)
    assert np.allclose(single.columns["sigma_v"], batch.columns["sigma_v"], rtol=0, atol=1e-14)
    # pure: a second run gives identical numbers
    again = simulate(make_loop("SMC"), short_step, progress=False, max_chunk=100)
    assert np.array_equal(again.columns["x_pst"], single.columns["x_pst"])


def test_meter_counts_the_mass_flow(smc_step_m2):
    """M2's load meter integrates max(sigma_v, 0): the held flows times Ts."""
    r = smc_step_m2["simple"]
    iv = r.intervals
    expect = np.sum(np.maximum(iv["sigma"], 0.0)) * 5e-3
    got = r.columns["mass_sl"][-1] + np.maximum(iv["sigma"][-1], 0.0) * 5e-3 / 5  # last saved point: Ts/5 early
    assert got == pytest.approx(expect, rel=1e-6)


def test_valve_command_schedule():
    T = 5e-3
    cmd = ValveCommand(on=jnp.array([1.0, 1.0, 0.0, 0.0]), t_off=jnp.array([T, 2e-3, 0.0, 0.0]))
    sch = cmd.to_schedule(1.0, T)
    u = lambda t: np.asarray(sch.value_at(t))  # noqa: E731
    assert u(1.0005).tolist() == [1, 1, 0, 0]
    assert u(1.0025).tolist() == [1, 0, 0, 0]  # big valve off at 2 ms
    assert u(1.0049).tolist() == [1, 0, 0, 0]
    assert float(np.min(np.asarray(sch.jump_times()))) == pytest.approx(1.002)
    assert np.asarray(cmd.duty(T)).tolist() == [1.0, 0.4, 0.0, 0.0]
    with pytest.raises(ValueError, match="IC1 violated"):
        ValveCommand(on=jnp.array([1.0, 0.0, 1.0, 0.0]), t_off=jnp.array([T, 0, T, 0])).to_schedule(0.0, T)


def test_loop_rejects_bad_settings(m2):
    from epcjax.control.loop import ClosedLoop, DirectMassFlow
    from epcjax.control.smc import SlidingMode

    with pytest.raises(ValueError, match="Ts must lie in"):
        ClosedLoop(plant=m2, controller=SlidingMode(), allocator=DirectMassFlow(), Ts=0.5)
    import epcjax

    with pytest.raises(ValueError, match="DirectMassFlow drives M2 only"):
        ClosedLoop(plant=epcjax.make_model("m1"), controller=SlidingMode(), allocator=DirectMassFlow())


def test_control_gives_the_action_step_applies(smc_step_m2, short_step):
    """`control` (the baseline's action without integrating, for the environment) at the first
    interval equals the sigma_v the vmapped loop applied; `smc_baseline` is SMC3/SMC4 on M0."""
    from epcjax.control.benchmark import make_loop, smc_baseline
    from epcjax.control.loop import control, init_state, rest_state
    from epcjax.control.massflow import DynamicDecomposition
    from epcjax.control.observer import HighGainObserver

    loop = make_loop("SMC")
    state = init_state(loop, rest_state(loop.plant, short_step.initial_stroke()), short_step)
    d = control(loop, state, short_step)
    assert float(d["cmd"].sigma) == pytest.approx(float(smc_step_m2["simple"].intervals["sigma"][0]), abs=1e-15)
    base = smc_baseline()
    assert base.plant.name == "m0" and isinstance(base.allocator, DynamicDecomposition)
    assert float(base.Ts) == 5e-3 and float(base.noise) == 0.0
    obs = smc_baseline(observer=True)
    assert isinstance(obs.estimator, HighGainObserver) and float(obs.noise) == pytest.approx(0.02)

"""Mass-flow control (Section 5.4): static levels, IC1 by construction (property test), the
measured characteristics and their inverse, and the dynamic decomposition's mean flow on M0."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from epcjax.control.base import Measurement
from epcjax.control.massflow import (
    COMBINATIONS,
    DynamicDecomposition,
    StaticDecomposition,
    load_lut,
    mean_flow_on_m0,
    valve_max_flows,
)
from epcjax.inputs import DutySchedule
from epcjax.params import default_params

T = 5e-3


def _meas(p_ch, p_sup=9.5e5, U_sup=24.0):
    z = jnp.zeros(())
    return Measurement(t=z, x_pst=z, p_ch=jnp.asarray(p_ch, float), U_sup=jnp.asarray(U_sup, float),
                       p_sup=jnp.asarray(p_sup, float))  # fmt: skip


@pytest.fixture(scope="module")
def lut():
    return load_lut()


@pytest.fixture(scope="module")
def commands(lut):
    static, dynamic = StaticDecomposition(), DynamicDecomposition(lut=lut)
    f_s = eqx.filter_jit(lambda s, m: static.command(s, m, T))
    f_d = eqx.filter_jit(lambda s, m: dynamic.command(s, m, T))
    return f_s, f_d


def test_static_levels_and_nearest_rule():
    p = default_params("m0")
    sd = StaticDecomposition(params=p)
    s = np.asarray(valve_max_flows(p, 3e5, 9.5e5))
    lv = np.asarray(sd.levels(3e5, 9.5e5))
    assert np.allclose(lv, [0, s[0], s[1], s[0] + s[1], -s[2], -s[3], -s[2] - s[3]])
    f = lambda sig: np.asarray(sd.command(jnp.asarray(sig), _meas(3e5), T).on)  # noqa: E731
    assert np.array_equal(f(0.4 * s[0]), COMBINATIONS[0])  # below half the small level: closed
    assert np.array_equal(f(0.6 * s[0]), COMBINATIONS[1])  # small load valve
    assert np.array_equal(f(10.0), COMBINATIONS[3])  # saturated demand: both load valves
    assert np.array_equal(f(-0.9 * s[3]), COMBINATIONS[5])  # big exhaust valve


@settings(max_examples=100, deadline=None)
@given(sigma=st.floats(-0.03, 0.03, allow_nan=False), p_ch=st.floats(1.0e5, 9.0e5), p_sup=st.floats(7e5, 12e5),
       U_sup=st.floats(16.0, 32.0))  # fmt: skip
def test_ic1_never_violated(commands, sigma, p_ch, p_sup, U_sup):
    """For any demand and IC2 disturbance, neither decomposition opens a load and an exhaust
    valve together; the schedules pass DutySchedule's own IC1/IC3 validation."""
    m = _meas(min(p_ch, p_sup), p_sup, U_sup)
    for f in commands:
        cmd = f(jnp.asarray(sigma), m)
        on, t_off = np.asarray(cmd.on), np.asarray(cmd.t_off)
        assert not (on[:2].max() > 0 and on[2:].max() > 0), (sigma, on)
        assert bool(cmd.ic1_ok())
        assert np.all((t_off >= 0) & (t_off <= T + 1e-15))
        assert np.allclose(t_off * 1e6, np.round(t_off * 1e6), atol=1e-6)  # 1 us resolution
        sched = cmd.to_schedule(0.0, T)
        DutySchedule(np.asarray(sched.t_switch), np.asarray(sched.values))  # raises on IC1/IC3
        # the direction follows the sign of the demand
        if on.max() > 0:
            assert (on[:2].max() > 0) == (sigma > 0)


def test_lut_is_monotone_and_invertible(lut):
    r = np.asarray(lut.ratio)
    assert np.all(np.diff(r, axis=-1) >= 0) and np.all(r[..., 0] == 0) and np.all(r[..., -1] == 1)
    for size in (0, 1):
        for ratio in (0.05, 0.3, 0.7, 0.95):
            d = lut.duty_for(size, ratio, 4e5, 24.0)
            assert float(lut.ratio_at(size, d, 4e5, 24.0)) == pytest.approx(ratio, abs=2e-3)


def test_dynamic_decomposition_small_first_then_big(commands):
    _, f_d = commands
    p = default_params("m0")
    s = np.asarray(valve_max_flows(p, 3e5, 9.5e5))
    c1 = f_d(jnp.asarray(0.5 * s[0]), _meas(3e5))
    assert np.asarray(c1.on).tolist() == [1, 0, 0, 0] and 0 < float(c1.t_off[0]) < T
    c2 = f_d(jnp.asarray(s[0] + 0.5 * s[1]), _meas(3e5))
    assert np.asarray(c2.on).tolist() == [1, 1, 0, 0] and float(c2.t_off[0]) == T and 0 < float(c2.t_off[1]) < T
    c3 = f_d(jnp.asarray(-0.005 * s[2]), _meas(3e5))  # below the dead band r_min
    assert np.asarray(c3.on).tolist() == [0, 0, 0, 0]


TOL = 0.08  # stated tolerance: mean flow within 8 % of the demand (24 cases: worst 7.0 %, bench/closed_loop.py --lut-check)


def test_mean_flow_matches_demand_on_m0(lut):
    """Steady PWM from the dynamic decomposition on M0's valves (p_ch held, 24 V): the mean flow
    over a period matches the demand within TOL across the table's range: the small valve alone
    at 5-80 % of its flow, small + big, load and exhaust, at two chamber pressures (8 cases;
    24 cases over the same range: bench/results/control/lut_check.md, worst 7.0 %)."""
    p = default_params("m0")
    f = eqx.filter_jit(lambda sig, pc: mean_flow_on_m0(sig, pc, 24.0, lut=lut)[::2])
    cases = []
    for p_ch, load, exh in ((1.5e5, (0.05, 0.8), (0.5,)), (3e5, (0.3,), (0.05, 0.8))):
        s = np.asarray(valve_max_flows(p, p_ch, 9.5e5))
        cases += [(fr * s[0], p_ch) for fr in load] + [(-fr * s[2], p_ch) for fr in exh]
    s = np.asarray(valve_max_flows(p, 1.5e5, 9.5e5))
    cases += [(s[0] + 0.3 * s[1], 1.5e5), (-(s[2] + 0.7 * s[3]), 1.5e5)]
    for sig, p_ch in cases:
        m, code = f(jnp.asarray(sig), jnp.asarray(p_ch))
        assert int(code) == 0
        assert abs(float(m) / sig - 1.0) < TOL, (sig, p_ch, float(m))

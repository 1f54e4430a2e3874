"""Mass-flow control (Section 5.4): static levels, IC1 by construction (property test), the
measured characteristics and their inverse, and the dynamic decomposition's mean flow on M0."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from epcjax.control.base import Measurement
from epcjax.control.massflow import (
    COMBINATIONS,
    DynamicDecomposition,
    StaticDecomposition,
    accumulate_pulses,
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


def test_lut_is_monotone_and_duty_for_inverts_ratio_at(lut):
    """The table's own consistency (not its physics): monotone from 0 to 1, and `duty_for` is
    the inverse of `ratio_at` on it. The table's values against the valve model are checked by
    bench/results/control/lut_check.md."""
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


_ACC = jax.jit(lambda s, d, lo, hi, f: accumulate_pulses(s, d, lo, hi, f, T))


_LIMIT = st.floats(1e-4, 5e-3)


@settings(max_examples=40, deadline=None)
@given(steps=st.lists(st.tuples(st.floats(-1.0, 1.0), _LIMIT, _LIMIT), min_size=1, max_size=30),
       fraction=st.floats(0.0, 0.5))  # fmt: skip
@example(steps=[(4.3e-308, 1e-4, 1e-4)], fraction=0.0)  # a subnormal demanded mass (flushed to 0)
# |m| one ulp above the threshold in numpy's arithmetic, not in XLA's (found by hypothesis)
@example(steps=[(-0.625, 0.00390625, 0.00390625), (0.375, 0.001953125, 0.003047488975676083)], fraction=0.375)
def test_accumulated_pulses_conserve_the_demanded_mass(steps, fraction):
    """Mass balance debt_new + sigma_cmd T = debt + sigma T (the commanded mass lags the demanded
    one by exactly the debt), commands within the limits, pulses only above the threshold, and
    |debt_new| <= max(threshold, |debt|), with limits that change every interval (the pressures)."""
    debt, commanded, demanded, thr_max = 0.0, 0.0, 0.0, 0.0
    for a, lo, hi in steps:
        sigma_min, sigma_max = -lo, hi
        sigma = a * (hi if a >= 0 else lo)  # a demand within the limits, as the env decodes it
        thr = fraction * T * max(hi, lo)
        s_cmd, d_new = (float(v) for v in _ACC(sigma, debt, sigma_min, sigma_max, fraction))
        m = debt + sigma * T
        assert d_new + s_cmd * T == pytest.approx(m, rel=1e-12, abs=1e-20)
        assert sigma_min - 1e-18 <= s_cmd <= sigma_max + 1e-18
        # XLA on CPU flushes subnormals to zero (found by hypothesis: m = 2.2e-313 kg did not fire
        # at fraction 0), so a subnormal m counts as 0 here
        m_xla = m if abs(m) >= np.finfo(float).tiny else 0.0
        # at the threshold itself, within the rounding of m = debt + sigma T and of thr (XLA and
        # numpy may round them apart by a few ulps of their operands), either decision is right
        at_threshold = abs(abs(m_xla) - thr) <= 8 * np.finfo(float).eps * max(abs(debt), abs(sigma * T), thr)
        assert (s_cmd != 0.0) == (abs(m_xla) > thr) or m_xla == 0.0 or at_threshold
        assert abs(d_new) <= max(thr, abs(debt)) * (1 + 1e-9) + 1e-20
        thr_max = max(thr_max, thr)
        assert abs(d_new) <= thr_max * (1 + 1e-9) + 1e-20
        debt, commanded, demanded = d_new, commanded + s_cmd * T, demanded + sigma * T
    assert commanded + debt == pytest.approx(demanded, rel=1e-9, abs=1e-18)


def test_accumulated_pulses_cancel_alternating_demands_and_merge_small_ones():
    lo, hi = -2e-3, 2e-3
    f = 0.05  # threshold 0.05 T hi = 5e-7 kg
    debt, fired = 0.0, 0
    for k in range(40):  # chatter: +-2 % of the limit, which the plain path would pulse each time
        s, debt = _ACC((-1) ** k * 0.02 * hi, debt, lo, hi, f)
        fired += float(s) != 0.0
    assert fired == 0 and abs(float(debt)) < 1e-12
    debt, n_fire = 0.0, 0
    for k in range(40):  # a steady 1.2 % demand: 4.8 % < 5 % after 4 intervals, one 6 % pulse every 5th
        s, debt = _ACC(0.012 * hi, debt, lo, hi, f)
        n_fire += float(s) != 0.0
    assert n_fire == 8

"""Inputs: schedules, validation (IC1, IC3, finiteness), padding, the ideal-valve mass flow."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import epcjax
from epcjax.inputs import DutySchedule, MassFlowSchedule, PiecewiseConstant
from epcjax.scenarios import N_SWITCH
from tests.conftest import N_SAVE


def test_from_pulses_values_and_right_continuity():
    d = DutySchedule.from_pulses({"sl": [(0.1, 0.2)], "se": [(0.3, 0.4)]})
    assert np.allclose(np.asarray(d.t_switch), [0.1, 0.2, 0.3, 0.4])
    at = lambda t: np.asarray(d.value_at(t)).tolist()  # noqa: E731
    assert at(0.0) == [0, 0, 0, 0]
    assert at(0.1) == [1, 0, 0, 0]  # right-continuous: on at t_on
    assert at(0.2) == [0, 0, 0, 0]  # off at t_off
    assert at(0.35) == [0, 0, 1, 0]
    assert at(5.0) == [0, 0, 0, 0]


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nonfinite_schedule_rejected(bad):
    with pytest.raises(ValueError, match="finite"):
        DutySchedule(jnp.asarray([0.1]), jnp.asarray([[0, 0, 0, 0], [bad, 0, 0, 0]]))
    with pytest.raises(ValueError, match="finite"):
        MassFlowSchedule(jnp.asarray([bad]), jnp.asarray([[0.0], [1e-3]]))


@given(st.floats(allow_nan=False, allow_infinity=False).filter(lambda v: v < 0 or v > 1))
def test_duty_outside_ic3_rejected_naming_value(v):
    with pytest.raises(ValueError, match="IC3") as err:
        DutySchedule.constant([0.0, v, 0.0, 0.0])
    assert "md_bl" in str(err.value)


def test_ic1_load_and_exhaust_together_rejected():
    with pytest.raises(ValueError, match=r"IC1 violated.*\[0.15, 0.2\)"):
        DutySchedule.from_pulses({"bl": [(0.1, 0.2)], "be": [(0.15, 0.3)]})
    ok = DutySchedule(jnp.asarray([0.1]), jnp.asarray([[0, 0, 0, 0], [1, 0, 1, 0]]), allow_ic1=True)
    assert ok.allow_ic1


def test_unsorted_switch_times_rejected():
    with pytest.raises(ValueError, match="non-decreasing"):
        PiecewiseConstant(jnp.asarray([0.2, 0.1]), jnp.zeros((3, 1)))


def test_padding_does_not_change_the_solution(models):
    m2 = models["m2"]
    d = DutySchedule.from_pulses({"sl": [(0.01, 0.05)], "bl": [(0.02, 0.04)]})
    y0 = jnp.asarray([1e5, 0.0, 0.0])
    # padded to the scenarios' length and saved on the session's grid: b reuses the compilation
    # of the scenario runs (tests/conftest.py), a (unpadded) compiles its own
    a = epcjax.solve(m2, d, y0, 0.08, n_save=N_SAVE)
    b = epcjax.solve(m2, d.padded(N_SWITCH), y0, 0.08, n_save=N_SAVE)
    assert np.allclose(np.asarray(a.y), np.asarray(b.y), rtol=1e-12, atol=1e-12)


def test_ideal_valve_flow_is_3_17(models):
    m2 = models["m2"]
    from epcjax.physics.ideal_valves import ideal_valve_flows, mass_flow_limits

    p = m2.params
    for pch in (1.5e5, 4e5, 8e5):
        s_in, s_out = ideal_valve_flows(jnp.asarray([1.0, 1.0, 0.0, 0.0]), pch, p, m2.smoothing)
        lo, hi = mass_flow_limits(pch, p, m2.smoothing)
        assert float(s_in) == pytest.approx(float(hi)) and float(s_out) == 0.0
        # (3.12) by hand, choked below Pi_crit = 0.5283
        Pi = min(max(pch / 9.5e5, 0.528281787717174), 1.0)
        psi = np.sqrt(7.0 * (Pi ** (2 / 1.4) - Pi ** (2.4 / 1.4)))
        A = 0.6 * np.pi * (0.0015**2 + 0.0035**2) / 4
        assert float(hi) == pytest.approx(A * 9.5e5 * psi / np.sqrt(287.14 * 293.0), rel=1e-3)
    assert float(mass_flow_limits(1e5, p, m2.smoothing)[0]) == 0.0  # no exhaust flow at p_amb (A6)

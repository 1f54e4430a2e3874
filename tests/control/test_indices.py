"""Index functions on hand-made signals with known answers, and the thesis' own chi row."""

from __future__ import annotations

import math

import numpy as np
import pytest

from epcjax.control import indices as I
from epcjax.control.base import X100
from epcjax.control.sequences import engagement_test, step_test

DT = 1e-4


def _ramp_response(t, t0, t_rise, x_from, x_to):
    """x goes linearly from x_from to x_to over [t0, t0 + t_rise]."""
    f = np.clip((t - t0) / t_rise, 0.0, 1.0)
    return x_from + f * (x_to - x_from)


def test_reference_sequences_match_model_md():
    s, e = step_test(), engagement_test()
    t = np.array([0.0, 0.49, 0.5, 2.49, 2.5, 4.5, 6.5, 8.9])
    assert np.allclose(np.asarray(s.value(t)) / X100, [0, 0, 1, 1, 0, 1, 0, 0])
    # engagement: 100 % on [3(k-1), 3(k-1)+1), jump to L_k, ramp -20 % over 2 s
    for k, L in enumerate((70, 60, 50, 40, 30, 20)):
        t0 = 3.0 * k
        v = np.asarray(e.value(np.array([t0 + 0.5, t0 + 1.0, t0 + 2.0, t0 + 2.999]))) / X100 * 100
        assert np.allclose(v, [100, L, L - 10, L - 20 + 0.01], atol=1e-6)
    assert float(s.horizon) == 9.0 and float(e.horizon) == 18.0
    r = e(1.5)
    assert float(r.r1) == pytest.approx(-0.1 * X100)  # -20 % over 2 s = -10 %/s


def test_step_indices_known_crossings():
    t = np.arange(0.0, 9.0 + DT / 2, DT)
    x = np.zeros_like(t)
    # two up-steps: linear rise over 0.2 s starting 0.01 s late; two down-steps: over 0.4 s
    for tu, td in ((0.5, 2.5), (4.5, 6.5)):
        up = (t >= tu) & (t < td)
        x[up] = _ramp_response(t[up], tu + 0.01, 0.2, 0.0, X100)
        down = (t >= td) & (t < td + 2.0)
        x[down] = _ramp_response(t[down], td + 0.02, 0.4, X100, 0.0)
    ind = I.step_indices(t, x)
    assert ind["T0-95%"] == pytest.approx(0.01 + 0.95 * 0.2, abs=1e-6)
    assert ind["T0-5%"] == pytest.approx(0.01 + 0.05 * 0.2, abs=1e-6)
    assert ind["T100-95%"] == pytest.approx(0.02 + 0.05 * 0.4, abs=1e-6)
    assert ind["T100-5%"] == pytest.approx(0.02 + 0.95 * 0.4, abs=1e-6)


def test_step_never_reached_is_nan_and_fails():
    t = np.arange(0.0, 9.0, DT)
    x = np.full_like(t, 0.5 * X100)
    ind = I.step_indices(t, x)
    assert math.isnan(ind["T0-95%"])
    full = {n: 0.0 for n in I.INDEX_NAMES}
    full.update(ind)
    assert not I.spec_pass(full)["T0-95%"]
    assert math.isnan(I.chi(full))


def test_engagement_settling_and_overshoot_known():
    ref = engagement_test()
    t = np.arange(0.0, 18.0, DT)
    xr = np.asarray(ref.value(t))
    x = xr.copy()
    # after each jump: linear descent from 100 % to the ramp over 0.1 s, then an undershoot
    # of known depth (2.5 %, 1.5 %, ...) decaying linearly back over 0.2 s
    depth = [2.5, 1.5, 4.0, 0.0, 1.0, 0.5]
    for k, tj in enumerate(I.ENGAGE_JUMP_TIMES):
        m = (t >= tj) & (t < tj + 0.1)
        x[m] = X100 + (t[m] - tj) / 0.1 * (xr[m] - X100)
        m2 = (t >= tj + 0.1) & (t < tj + 0.3)
        x[m2] = xr[m2] - depth[k] / 100 * X100 * (1 - (t[m2] - tj - 0.1) / 0.2)
    ind = I.engagement_indices(t, x, xr)
    for k, tj in enumerate(I.ENGAGE_JUMP_TIMES):
        a = 100.0 - (70, 60, 50, 40, 30, 20)[k]
        # the band is entered during the descent when |e| = (a + 10 tau)(1 - 10 tau) = 5 [%]
        t_enter = (-(10 * a - 10) + math.sqrt((10 * a - 10) ** 2 - 400 * (5 - a))) / 200
        assert ind[f"T{k + 1}"] == pytest.approx(t_enter, abs=2e-4)
        assert ind[f"s{k + 1}"] == pytest.approx(depth[k], abs=1e-3)


def test_eps2_known_value():
    """|eps|_2 (5.30) is the mean absolute error in % of X100 (MODEL.md 7); the printed form and
    the RMS over the mean reference are the other two readings, by their closed forms."""
    t = np.linspace(0.0, 2.0, 20001)
    xr = np.full_like(t, 0.8 * X100)
    x = xr * 0.9  # constant error 0.08 X100 = 10 % of the (constant) mean reference
    assert I.eps2(t, xr, x) == pytest.approx(8.0, rel=1e-12)  # 100 e / X100
    assert I.eps2_rms(t, xr, x) == pytest.approx(10.0, rel=1e-12)  # 100 e / mean(x_ref)
    assert I.eps2_printed(t, xr, x) == pytest.approx(1.0, rel=1e-12)  # 100 (e / mean(x_ref))^2
    # half the time a 20 % error of the mean (0.16 X100), then none (the jump within one sample)
    x2 = np.where(t < 1.0, xr * 0.8, xr)
    assert I.eps2(t, xr, x2) == pytest.approx(0.5 * 16.0, rel=1e-3)
    assert I.eps2_rms(t, xr, x2) == pytest.approx(20.0 * math.sqrt(0.5), rel=1e-3)
    assert I.eps2_printed(t, xr, x2) == pytest.approx(0.5 * 4.0, rel=1e-3)


def test_chi_of_the_spec_column_is_016():
    assert round(I.chi(I.SPEC), 2) == 0.16


def _printed_interval(name: str, v: float) -> tuple[float, float]:
    """The range a printed Table 5.1 entry stands for (half a unit of its last digit)."""
    h = 0.05 if name.startswith("s") and name[1:].isdigit() else (0.005 if name.startswith("eps2") else 0.0005)
    return max(0.0, v - h), v + h


@pytest.mark.parametrize("controller", I.CONTROLLERS)
def test_thesis_chi_row_from_its_own_entries(controller):
    """chi (5.31) of Table 5.1's printed entries: 0.99 LQ, 1.16 Hinf, 1.18 SMC, 0.44, 0.53, 1.18
    SMC1-3 (and 0.38 SMC4): within 0.011 of the printed chi, and the printed chi lies inside the
    interval that the rounding of the entries allows."""
    row = I.THESIS_TABLE[controller]
    central = I.chi(row)
    lo = I.chi({n: _printed_interval(n, row[n])[1] for n in I.INDEX_NAMES})
    hi = I.chi({n: _printed_interval(n, row[n])[0] for n in I.INDEX_NAMES})
    printed = row["chi"]
    assert abs(central - printed) <= 0.011, (controller, central, printed)
    assert lo - 0.005 <= printed <= hi + 0.005, (controller, lo, hi, printed)


def test_chi_row_with_wrong_weights_would_fail():
    """The test above can fail: with weight 1 on the overshoots SMC4's chi drops far from 0.38."""
    row = I.THESIS_TABLE["SMC4"]
    w = {n: (1.0 if n.startswith("s") and n[1:].isdigit() else I.WEIGHTS[n]) for n in I.INDEX_NAMES}
    total = sum(w[n] * row[n] ** 2 for n in I.INDEX_NAMES)
    assert abs(1 / math.sqrt(total) - row["chi"]) > 0.02


def test_actuations_count_switch_ons():
    T = 5e-3
    on = np.array([[1, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 1, 1], [0, 0, 1, 1], [0, 0, 0, 0]], float)
    t_off = np.array([[T, 0, 0, 0], [T, 0, 0, 0], [2e-3, 0, 0, 0], [0, 0, 1e-3, T], [0, 0, T, T], [0] * 4], float)
    # sl: on at 0, stays, stays, closes early -> 1; se: on at 3 (closes early), on at 4 -> 2; be: on at 3, stays -> 1
    assert I.actuations(on, t_off, T) == 4


def test_air_mass():
    assert I.air_mass(np.array([0.0, 1e-4, 3e-4])) == pytest.approx(3e-4)


def test_spec_pass_boundaries():
    """Every one of the 18 spec entries passes at its limit and fails just above it."""
    assert len(I.INDEX_NAMES) == 18
    for name in I.INDEX_NAMES:
        ind = dict(I.SPEC)
        assert I.spec_pass(ind)[name], name
        ind[name] = I.SPEC[name] * 1.01 + 1e-6
        assert not I.spec_pass(ind)[name], name

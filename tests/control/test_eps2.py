"""|eps|_2 (5.30) as MODEL.md 7 reads it, eps2 = 100/T int |x_ref - x_pst| dt / X100 [%], and the
two reported-only readings (printed form, RMS over the mean reference) against closed forms and
invariance properties; chi and spec_pass take the mean-absolute eps2 and ignore the others."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from epcjax.control import indices as I
from epcjax.control.base import X100


def _grid(T=2.0, n=40001, t0=0.0):
    return np.linspace(t0, t0 + T, n)


@pytest.mark.parametrize("e_pct", [0.0, 0.5, 3.0, 6.0, -4.0, 150.0])
def test_constant_offset_gives_its_percentage_of_x100(e_pct):
    """A constant error e gives eps2 = 100 |e| / X100 exactly, on any grid and any reference."""
    t = np.sort(np.concatenate([[0.0, 3.0], np.random.default_rng(1).uniform(0.0, 3.0, 500)]))
    xr = X100 * (0.2 + 0.6 * np.sin(t) ** 2)  # the reference's shape does not matter
    e = e_pct / 100 * X100
    assert I.eps2(t, xr, xr - e) == pytest.approx(abs(e_pct), rel=1e-12, abs=1e-12)


def test_triangle_error_mean_absolute_value():
    """A triangle wave of amplitude A (kinks and zeros on samples: trapezoid exact): mean |e| = A/2."""
    A, P, n_per = 0.04 * X100, 0.2, 400  # 4 % of X100, 0.2 s period
    t = np.linspace(0.0, 10 * P, 10 * n_per + 1)
    phase = (t / P) % 1.0
    e = A * (1.0 - 4.0 * np.abs(phase - 0.5))  # -A at 0, +A at P/2, zeros at P/4, 3P/4
    xr = np.full_like(t, 0.5 * X100)
    assert I.eps2(t, xr, xr - e) == pytest.approx(100 * (A / 2) / X100, rel=1e-12)  # 2 %


def test_sine_error_mean_absolute_value_and_the_other_readings():
    """e = A sin(2 pi t / P) over whole periods, constant reference R:
    mean |e| = 2A/pi, mean e^2 = A^2/2 -> eps2 = 200 A/(pi X100), printed 100 A^2/(2 R^2),
    RMS 100 A/(sqrt(2) R)."""
    A, R, P = 0.03 * X100, 0.6 * X100, 0.25
    t = np.linspace(0.0, 8 * P, 8 * 2000 + 1)
    e = A * np.sin(2 * np.pi * t / P)
    xr = np.full_like(t, R)
    assert I.eps2(t, xr, xr - e) == pytest.approx(200 * A / (math.pi * X100), rel=1e-6)
    assert I.eps2_printed(t, xr, xr - e) == pytest.approx(100 * A**2 / (2 * R**2), rel=1e-9)
    assert I.eps2_rms(t, xr, xr - e) == pytest.approx(100 * A / (math.sqrt(2) * R), rel=1e-9)


def test_printed_and_rms_forms_normalise_by_the_mean_reference():
    """Reference ramp 0 -> R over T (mean R/2, exact for the trapezoid), constant error e:
    printed = 100 (2e/R)^2, RMS = 100 (2e/R), and eps2 = 100 e / X100 does not see R."""
    t = _grid(T=3.0, n=3001)
    R, e = 0.8 * X100, 0.01 * X100
    xr = R * t / t[-1]
    assert I.eps2_printed(t, xr, xr - e) == pytest.approx(100 * (2 * e / R) ** 2, rel=1e-12)
    assert I.eps2_rms(t, xr, xr - e) == pytest.approx(100 * 2 * e / R, rel=1e-12)
    assert I.eps2(t, xr, xr - e) == pytest.approx(1.0, rel=1e-12)


def test_step_test_rise_delay_closed_form():
    """The step test with x_pst = x_ref delayed by d (four 100 % steps in 9 s): |e| = X100 for
    4 d s, so eps2 = 100 * 4 d / 9 - for d = 0.1 s 4.44 %, well inside the 6 % spec."""
    from epcjax.control.sequences import step_test

    ref, d = step_test(), 0.1
    t = np.arange(0.0, 9.0 + 5e-5, 1e-4)
    xr, x = np.asarray(ref.value(t)), np.asarray(ref.value(np.maximum(t - d, 0.0)))
    assert I.eps2(t, xr, x) == pytest.approx(100 * 4 * d / 9.0, rel=2e-3)


sig = st.lists(st.floats(-2.0, 2.0, allow_nan=False), min_size=3, max_size=60)


def _signals(vals, seed):
    """A random increasing grid with the error ``vals`` [X100] about a random reference."""
    rng = np.random.default_rng(seed)
    n = len(vals)
    t = np.cumsum(np.concatenate([[0.0], rng.uniform(1e-3, 1e-1, n - 1)]))
    xr = X100 * rng.uniform(0.1, 1.0, n)
    return t, xr, xr - X100 * np.asarray(vals)


@settings(max_examples=60, deadline=None)
@given(sig, st.integers(0, 2**16))
def test_eps2_sign_symmetry_and_shift_invariance(vals, seed):
    """eps2 depends on |x_ref - x_pst| only: mirroring the error, swapping the two signals, a
    common offset and a shift of the time origin leave it unchanged."""
    t, xr, x = _signals(vals, seed)
    v = I.eps2(t, xr, x)
    assert I.eps2(t, xr, 2 * xr - x) == pytest.approx(v, rel=1e-12, abs=1e-12)
    assert I.eps2(t, x, xr) == pytest.approx(v, rel=1e-12, abs=1e-12)
    assert I.eps2(t, xr + 3e-3, x + 3e-3) == pytest.approx(v, rel=1e-9, abs=1e-9)
    assert I.eps2(t + 7.0, xr, x) == pytest.approx(v, rel=1e-9, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(sig, st.integers(0, 2**16), st.floats(0.1, 10.0))
def test_eps2_scales_with_x100(vals, seed, k):
    """Strokes and X100 scaled together leave eps2 unchanged; X100 alone scales it by 1/k; the
    printed and RMS forms are invariant under scaling the strokes."""
    t, xr, x = _signals(vals, seed)
    v = I.eps2(t, xr, x)
    assert I.eps2(t, k * xr, k * x, x100=k * X100) == pytest.approx(v, rel=1e-9, abs=1e-12)
    assert I.eps2(t, xr, x, x100=k * X100) == pytest.approx(v / k, rel=1e-9, abs=1e-12)
    assert I.eps2_rms(t, k * xr, k * x) == pytest.approx(I.eps2_rms(t, xr, x), rel=1e-9, abs=1e-12)
    assert I.eps2_printed(t, k * xr, k * x) == pytest.approx(I.eps2_printed(t, xr, x), rel=1e-9, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(sig, sig, st.integers(0, 2**16))
def test_eps2_is_additive_over_concatenated_intervals(a, b, seed):
    """Two intervals joined at a shared sample: T eps2 = T_a eps2_a + T_b eps2_b."""
    ta, xra, xa = _signals(a, seed)
    tb, xrb, xb = _signals(b, seed + 1)
    tb = tb + ta[-1]
    xrb, xb = xrb - xrb[0] + xra[-1], xb - xb[0] + xa[-1]  # continuous at the joint
    t, xr, x = np.concatenate([ta, tb[1:]]), np.concatenate([xra, xrb[1:]]), np.concatenate([xa, xb[1:]])
    Ta, Tb = ta[-1] - ta[0], tb[-1] - tb[0]
    whole = I.eps2(t, xr, x) * (Ta + Tb)
    assert whole == pytest.approx(I.eps2(ta, xra, xa) * Ta + I.eps2(tb, xrb, xb) * Tb, rel=1e-9, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(sig, st.integers(0, 2**16))
def test_the_three_readings_are_related(vals, seed):
    """printed = RMS^2 / 100 exactly, and mean |e| <= RMS(e) (Jensen, trapezoid weights >= 0):
    eps2 X100 / |mean(x_ref)| <= eps2_rms."""
    t, xr, x = _signals(vals, seed)
    rms, pr = I.eps2_rms(t, xr, x), I.eps2_printed(t, xr, x)
    assert pr == pytest.approx(rms**2 / 100, rel=1e-12, abs=1e-15)
    mean_ref = np.trapezoid(xr, t) / (t[-1] - t[0])
    assert I.eps2(t, xr, x) * X100 / abs(mean_ref) <= rms * (1 + 1e-12) + 1e-12


def test_chi_and_spec_pass_use_eps2_and_ignore_the_reported_forms():
    """all_indices: eps2_step / eps2_engagement are the mean absolute errors; the printed and RMS
    columns are reported beside them and change neither chi nor spec_pass."""
    from epcjax.control.sequences import engagement_test, step_test

    t_s = np.arange(0.0, 9.0 + 5e-5, 1e-4)
    t_e = np.arange(0.0, 18.0 + 5e-5, 1e-4)
    xr_s, xr_e = np.asarray(step_test().value(t_s)), np.asarray(engagement_test().value(t_e))
    off = 0.02 * X100  # 2 % below the reference throughout: eps2 = 2 % in both tests
    out = I.all_indices({"t": t_s, "x_ref": xr_s, "x_pst": xr_s - off}, {"t": t_e, "x_ref": xr_e, "x_pst": xr_e - off})
    assert set(out) == set(I.INDEX_NAMES) | {"chi"} | set(I.EPS2_EXTRA_NAMES)
    assert out["eps2_step"] == pytest.approx(2.0, rel=1e-12)
    assert out["eps2_engagement"] == pytest.approx(2.0, rel=1e-12)
    m_s, m_e = np.trapezoid(xr_s, t_s) / 9.0, np.trapezoid(xr_e, t_e) / 18.0
    assert out["eps2_rms_step"] == pytest.approx(100 * off / m_s, rel=1e-12)
    assert out["eps2_printed_engagement"] == pytest.approx(100 * (off / m_e) ** 2, rel=1e-12)
    core = {n: out[n] for n in I.INDEX_NAMES}
    assert out["chi"] == I.chi(core)
    skewed = {**out, **{n: 1e6 for n in I.EPS2_EXTRA_NAMES}}
    assert I.chi(skewed) == out["chi"] and I.spec_pass(skewed) == I.spec_pass(core)
    assert set(I.spec_pass(out)) == set(I.INDEX_NAMES)
    assert I.spec_pass(out)["eps2_step"] and I.spec_pass(out)["eps2_engagement"]
    # 0.01 w eps2^2 enters chi: eps2 = 2 % in both tests against eps2 = 0
    rest = sum(I.WEIGHTS[n] * core[n] ** 2 for n in I.INDEX_NAMES if not n.startswith("eps2"))
    assert out["chi"] == pytest.approx(1 / math.sqrt(rest + 2 * 0.01 * 2.0**2), rel=1e-12)

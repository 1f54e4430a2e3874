"""The smooth-switch vocabulary: exact outside the band, continuous inside, hard in the limit."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from epcjax import switches as sw

xs = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False)
widths = st.floats(min_value=1e-6, max_value=2.0)


@given(xs, widths)
def test_exact_outside_band(x, w):
    if abs(x) >= w / 2:
        assert float(sw.step(x, w)) == float(sw.step(x, None))
        assert float(sw.ramp(x, w)) == float(sw.ramp(x, None))
        assert float(sw.sign(x, w)) == float(sw.sign(x, None))


@given(xs, widths)
def test_step_above_band_starts_at_zero(x, w):
    s = float(sw.step(x, w, edge="above"))
    if x <= 0:
        assert s == 0.0
    if x >= w:
        assert s == 1.0
    assert 0.0 <= s <= 1.0


@given(xs, widths)
def test_ramp_slope_is_step_and_bounds(x, w):
    slope = float(jax.grad(lambda v: sw.ramp(v, w))(jnp.asarray(x)))
    assert np.isclose(slope, float(sw.step(x, w)), atol=1e-12)
    r = float(sw.ramp(x, w))
    # max(0, x) <= ramp <= max(0, x) + 3w/32 (the largest gap, at x = 0: w (1/8 - 1/32))
    assert max(0.0, x) - 1e-12 <= r <= max(0.0, x) + 3 * w / 32 + 1e-12


@given(st.floats(-5, 5), st.floats(-5, 5), widths)
def test_smax_smin_bracket_and_sum(a, b, w):
    hi, lo = float(sw.smax(a, b, w)), float(sw.smin(a, b, w))
    assert hi >= max(a, b) - 1e-9 and lo <= min(a, b) + 1e-9
    assert np.isclose(hi + lo, a + b, atol=1e-9)  # smooth max + smooth min = a + b


@given(xs, st.floats(0.1, 1.0))
def test_clip_within_bounds(x, w):
    lo, hi = -1.0, 1.5
    c = float(sw.clip(x, lo, hi, w))
    assert lo - 1e-12 <= c <= hi + 1e-12
    if x <= lo - w / 2 or x >= hi + w / 2 or (lo + w / 2 <= x <= hi - w / 2):
        assert np.isclose(c, np.clip(x, lo, hi), atol=1e-12)


def test_smooth_converges_to_hard():
    x = jnp.linspace(-1, 1, 2001)
    errs = [float(jnp.max(jnp.abs(sw.ramp(x, w) - sw.ramp(x, None)))) for w in (0.4, 0.2, 0.1, 0.05)]
    assert all(b < a for a, b in zip(errs, errs[1:]))
    assert np.isclose(errs[-1], 3 * 0.05 / 32)


@settings(max_examples=50)
@given(widths)
def test_step_is_c1(w):
    # The derivative is continuous at both band edges (C1): one-sided slopes agree.
    d = jax.grad(lambda v: sw.step(v, w))
    for edge in (-w / 2, w / 2):
        left, right = float(d(jnp.asarray(edge - 1e-9 * w))), float(d(jnp.asarray(edge + 1e-9 * w)))
        assert abs(left - right) <= 1e-6 / w


@given(xs, widths)
def test_ramp_above_is_exact_outside_and_below_max(x, w):
    r = float(sw.ramp(x, w, edge="above"))
    if x <= 0:
        assert r == 0.0
    if x >= w:
        assert r == x
    assert -1e-15 <= r <= max(0.0, x) + 1e-15
    slope = float(jax.grad(lambda v: sw.ramp(v, w, edge="above"))(jnp.asarray(x)))
    assert -1e-12 <= slope <= 4.0 / 3.0 + 1e-12  # monotone; max slope of 2s^2 - s^3 is 4/3 at s = 2/3


def test_clip_lower_edge_above_is_exact_at_lo():
    x = jnp.linspace(-1.0, 0.0, 11)
    assert np.all(np.asarray(sw.clip(x, 0.0, 1.0, 0.1, lo_edge="above")) == 0.0)

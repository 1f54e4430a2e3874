"""The overshoot term of the reward (`envs.rewards.overshoot`, `overshoot_peak`, ``w_over``):
the overshoot below a reference that entered its segment downwards, the segment's peak, and the
sum of the term over a test against Table 5.1's s_k as `epcjax.control.indices` computes them."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from epcjax.control.base import X100
from epcjax.control.indices import ENGAGE_S_NAMES, engagement_indices
from epcjax.control.sequences import ENGAGE_JUMP_TIMES, engagement_test
from envs.core import ClutchCore
from envs.rewards import overshoot, overshoot_peak, reward

TS = 5e-3


@pytest.mark.parametrize(
    "t, x_pst, expected",
    [
        (1.5, 1.7e-3, 0.03),  # below a reference that jumped down: 0.3 mm = 3 % of X100
        (1.5, 2.4e-3, 0.0),  # above it: lag, not an overshoot
        (2.5, 1.0e-3, 0.05),  # below the continuous ramp down (1.5 mm at t = 2.5 s)
        (3.2, 8.6e-3, 0.0),  # above a reference that jumped up: not weighed by (5.31)
        (3.2, 3.0e-3, 0.0),  # far below it: lag
        (3.7, 7.0e-3, 0.0),  # below a hold entered without a jump: no direction, no overshoot
        (0.5, 4.0e-3, 0.0),  # below the first segment, a hold
    ],
)
def test_overshoot_is_the_distance_below_a_reference_that_entered_downwards(hand_reference, t, x_pst, expected):
    assert float(overshoot(hand_reference, t, x_pst)) == pytest.approx(expected, abs=1e-12)


def test_the_peak_carries_inside_a_segment_and_restarts_in_the_next(hand_reference):
    def peak(*a):
        return tuple(float(v) for v in overshoot_peak(hand_reference, *a))

    assert peak(1.5, 1.505, 0.04, 1.9e-3) == pytest.approx((0.04, 0.04))  # 1 % now, 4 % before
    assert peak(1.5, 1.505, 0.01, 1.7e-3) == pytest.approx((0.01, 0.03))  # a new peak
    assert peak(2.998, 3.003, 0.04, 7.9e-3) == (0.0, 0.0)  # the jump up at 3 s: restarted


_PARAMS = ClutchCore(model="m1").default_params(w_over=2.0)


@jax.jit
def _over_terms(ref, x_pst):
    """The ``reward_over`` of each interval of a run sampled at t_k = k Ts (x_pst (n,) [m])."""
    t = jnp.arange(x_pst.shape[0]) * TS

    def body(peak, inp):
        t0, t1, x1 = inp
        before, new = overshoot_peak(ref, t0, t1, peak, x1)
        return new, reward(0.0, 0, 0.0, False, _PARAMS, 0.0, new, before)[1]["reward_over"]

    return jax.lax.scan(body, jnp.asarray(0.0), (t[:-1], t[1:], x_pst[1:]))[1]


@settings(max_examples=15, deadline=None)
@given(amp=st.lists(st.floats(0.0, 0.06), min_size=6, max_size=6),
       at=st.lists(st.floats(0.05, 1.9), min_size=6, max_size=6),
       width=st.floats(0.01, 0.3))  # fmt: skip
def test_the_term_sums_to_w_over_times_the_squared_s_k_of_the_engagement_test(amp, at, width):
    """On the engagement test, a piston that lags after every jump up, rings above 100 % after it
    and dips below each ramp by a bump of any height, place and width is charged w_over sum_k
    s_k^2 (s_k in %) over the test, s_k as `engagement_indices` measures them on the same
    samples."""
    ref = engagement_test()
    t = np.arange(3601) * TS
    x_ref = np.asarray(ref.value(t))
    dip = sum(a * X100 * np.exp(-(((t - tj - c) / width) ** 2)) for a, tj, c in zip(amp, ENGAGE_JUMP_TIMES, at))
    # below the reference after its jumps up at 3, 6, ..., 15 s (not at 18 s: the test ends on a ramp)
    since_up = t - np.floor(t / 3.0) * 3.0
    lag = np.where(t < 17.0, 0.3 * X100 * np.exp(-since_up / 0.05), 0.0)
    ring = np.where((t < 17.0) & (t >= 3.0), 0.08 * X100 * np.exp(-(((since_up - 0.4) / 0.1) ** 2)), 0.0)
    x = x_ref - dip - lag + ring
    s = np.array([engagement_indices(t, x, x_ref)[n] for n in ENGAGE_S_NAMES])
    total = -float(np.sum(np.asarray(_over_terms(ref, jnp.asarray(x)))))
    assert total == pytest.approx(2.0 * np.sum(s**2), rel=1e-9, abs=1e-9)

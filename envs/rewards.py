"""The reward of one control interval k -> k+1 (weights in `EnvParams`):

    r = - w_track |e| (w_pos if e > 0 else 1)   e = (x_ref - x_pst)/X100 at t_{k+1}, clipped to [-2, 2]  (R2, R3)
        - w_act  n_act                           valve switch-on events in the interval                  (R7)
        - w_air  m_air / 1 g                     air taken through the load valves                      (R8)
        - w_ic1  [IC1 projected]
        - w_band max(|e| - 4 %, 0)                once the reference has not jumped for 0.3 s         (Section 5.6 band)
        - w_over (m_{k+1}^2 - m_k^2)               m the largest overshoot of the segment so far [%]   ((5.31)'s s_k)

A positive error x_ref > x_pst is the piston below its reference, i.e. an overshoot in the
engagement direction (the s_k of Table 5.1), which R3 asks to attenuate most. A non-finite
reward is replaced by -10.

The overshoot term charges each segment of the reference entered downwards (a jump and its ramp,
the window of s_k) the square of its largest overshoot (`overshoot`) once, as it grows: summed
over the segment it is w_over m^2 in %^2, the form in which (5.31) weighs s1..s6 (0.75 per
%^2), where a linear cost on e > 0 charges a 1 % overshoot as little as 1 % of lag behind a
jump up.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from epcjax.control.base import X100

from .params import TS

# The band of Section 5.6 (+/-5 % of X100; the cost starts at 4 % to keep a margin) and the time
# after a jump of the reference before the band is required (T1..T6 <= 0.10..0.40 s).
BAND = 0.04
BAND_SETTLE = 0.3
# a change of the reference by more than this (fraction of X100) within BAND_SETTLE is a jump (the
# test ramps change 20 % in 2 s, i.e. 3 % in 0.3 s; the jumps 20-100 %)
JUMP = 0.1


def band_excess(ref, t, x_pst, band: float = BAND, settle: float = BAND_SETTLE) -> Float[Array, ""]:
    """``max(|x_ref(t) - x_pst|/X100 - band, 0)`` where the reference ``ref`` has moved by less
    than `JUMP` of X100 over ``[t - settle, t]`` (no recent jump) and ``t >= settle`` (an episode
    starts from rest anywhere), else 0 [-]; t [s], x_pst [m]."""
    r_now = ref.value(t)
    settled = (jnp.abs(r_now - ref.value(jnp.maximum(t - settle, 0.0))) < JUMP * X100) & (t >= settle)
    return jnp.where(settled, jnp.maximum(jnp.abs(r_now - x_pst) / X100 - band, 0.0), 0.0)


def overshoot(ref, t, x_pst) -> Float[Array, ""]:
    """How far x_pst [m] is below the reference at t [s] where the reference entered its segment
    downwards (`epcjax.control.sequences.Reference.entry_direction`: a jump or ramp in the
    engagement direction), in X100 [-], >= 0: ``max(x_ref - x_pst, 0)/X100`` there, the s_k of
    Table 5.1 (the piston past the touch point or below the engagement ramp), else 0. Clipped at
    2 as `tracking_error`. The lag behind a jump is not an overshoot; neither is a piston above a
    reference that jumped up: (5.31) does not weigh it, and a cost on it held a trained policy at
    91 % after every step to 100 % (docs/rl.md)."""
    e = tracking_error(ref, t, x_pst)
    return jnp.where(ref.entry_direction(t) < 0, jnp.maximum(e, 0.0), 0.0)


def overshoot_peak(ref, t0, t1, peak, x_pst) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """``(before, after)``: the largest `overshoot` of the segment that holds t1 [s] before and
    after the interval (t0, t1] [-]. ``before`` is ``peak`` (the one up to t0) inside one segment
    and 0 when the reference entered a new segment in (t0, t1]; ``after`` also counts the
    overshoot at t1 (x_pst [m] at t1)."""
    before = jnp.where(ref.segment(t1) == ref.segment(t0), peak, 0.0)
    return before, jnp.maximum(before, overshoot(ref, t1, x_pst))


def tracking_error(ref, t, x_pst) -> Float[Array, ""]:
    """e = (x_ref(t) - x_pst)/X100, clipped to [-2, 2] [-]; ``ref`` a `Reference`, t [s], x_pst [m]."""
    return jnp.clip((ref.value(t) - x_pst) / X100, -2.0, 2.0)


def actuations(prev_on, prev_t_off, on) -> Int[Array, ""]:
    """Valve switch-on events of an interval (R7): valves commanded open (``on``, (4,)) that were
    not already open at the end of the previous interval (``prev_on`` with ``prev_t_off`` >= Ts)."""
    open_at_end = (prev_on > 0.5) & (prev_t_off >= TS - 1e-12)
    return jnp.sum((on > 0.5) & ~open_at_end).astype(jnp.int32)


def load_air(dm) -> Float[Array, ""]:
    """Air taken through the load valves [kg]: the (4,) valve-meter increments [sl, bl, se, be]
    of the interval, load pair summed, floored at 0."""
    return jnp.maximum(dm[0] + dm[1], 0.0)


def reward(e, n_act, air, ic1, params, band=0.0, peak=0.0, peak_before=0.0) -> tuple[Float[Array, ""], dict]:
    """``(r, terms)`` of the module docstring: e [-], n_act [-], air [kg], ic1 (bool), band the
    `band_excess` [-], ``peak`` / ``peak_before`` the segment's `overshoot_peak` after / before the
    interval [-] (``peak_before`` 0 when a new segment began); ``terms`` has the signed terms
    ``reward_track``, ``reward_act``, ``reward_air``, ``reward_ic1``, ``reward_band``,
    ``reward_over`` (their sum is r where r is finite)."""
    track = params.w_track * jnp.abs(e) * jnp.where(e > 0, params.w_pos, 1.0)
    over = params.w_over * ((100.0 * peak) ** 2 - (100.0 * peak_before) ** 2)  # in %^2, as (5.31)
    r = -(track + params.w_act * n_act + params.w_air * 1e3 * air + params.w_ic1 * ic1 + params.w_band * band + over)
    r = jnp.nan_to_num(r, nan=-10.0, posinf=-10.0, neginf=-10.0)
    terms = dict(reward_track=-track, reward_act=-params.w_act * n_act, reward_air=-params.w_air * 1e3 * air,
                 reward_ic1=-params.w_ic1 * ic1, reward_band=-params.w_band * band, reward_over=-over)  # fmt: skip
    return r, terms

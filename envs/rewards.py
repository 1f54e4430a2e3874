"""The reward of one control interval k -> k+1 (weights in `EnvParams`):

    r = - w_track |e| (w_pos if e > 0 else 1)   e = (x_ref - x_pst)/X100 at t_{k+1}, clipped to [-2, 2]  (R2, R3)
        - w_act  n_act                           valve switch-on events in the interval                  (R7)
        - w_air  m_air / 1 g                     air taken through the load valves                      (R8)
        - w_ic1  [IC1 projected]
        - w_band max(|e| - 4 %, 0)                once the reference has not jumped for 0.3 s         (Section 5.6 band)

A positive error x_ref > x_pst is the piston below its reference, i.e. an overshoot in the
engagement direction (the s_k of Table 5.1), which R3 asks to attenuate most. A non-finite
reward is replaced by -10.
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


def reward(e, n_act, air, ic1, params, band=0.0) -> tuple[Float[Array, ""], dict]:
    """``(r, terms)`` of the module docstring: e [-], n_act [-], air [kg], ic1 (bool), band the
    `band_excess` [-]; ``terms`` has the signed terms ``reward_track``, ``reward_act``,
    ``reward_air``, ``reward_ic1``, ``reward_band`` (their sum is r where r is finite)."""
    track = params.w_track * jnp.abs(e) * jnp.where(e > 0, params.w_pos, 1.0)
    r = -(track + params.w_act * n_act + params.w_air * 1e3 * air + params.w_ic1 * ic1 + params.w_band * band)
    r = jnp.nan_to_num(r, nan=-10.0, posinf=-10.0, neginf=-10.0)
    terms = dict(reward_track=-track, reward_act=-params.w_act * n_act, reward_air=-params.w_air * 1e3 * air,
                 reward_ic1=-params.w_ic1 * ic1, reward_band=-params.w_band * band)  # fmt: skip
    return r, terms

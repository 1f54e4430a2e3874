"""The reference family of the training episodes (pure JAX, one `Reference` shape for all).

Every reference is a piecewise-linear signal with jumps, `epcjax.control.sequences.Reference`
with `N_SEGMENTS` = 12 segments (the shape of the Section 5.6 tests, so the thesis sequences and
random ones share one compiled env). Strokes in units of X100 = 10 mm (0 = engaged, 1 = fully
disengaged, as in Section 5.6). A draw picks one of three kinds with equal probability:

0. **steps**: jumps between levels, 60 % of them to exactly 0 % or 100 % (the step test,
   Fig. 5.14), the others to uniform levels;
1. **engagement / launch**: alternating holds at a disengaged level (65-100 %) and jumps to a
   touch point L in [20, 70] % followed by a ramp in the engagement direction of 5-20 % over
   0.5-2 s (the engagement test, Fig. 5.15; the launches of Figs. 5.22-5.23), a fifth of the
   touch-point jumps go to 0 % (fully engaged at the end of a launch);
2. **mixed**: each event a jump, a jump with a ramp, or a continuous ramp from the current value
   to a random level (either direction).

Event times: the first at 0.05-0.35 s, then gaps of 0.25-1.0 s (kind 0, 1) or 0.2-0.8 s (kind 2)
until the horizon; values are kept in [0 %, 100 %] by limiting each ramp's slope.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import PRNGKeyArray

from epcjax.control.base import X100
from epcjax.control.sequences import N_SEGMENTS, Reference

N_EVENTS = N_SEGMENTS - 1


def random_reference(key: PRNGKeyArray, horizon) -> Reference:
    """One draw of the family (see the module docstring) on [0, ``horizon``] s."""
    horizon = jnp.asarray(horizon, dtype=float)
    ks = jax.random.split(key, 8)
    kind = jax.random.randint(ks[0], (), 0, 3)
    gap_lo = jnp.where(kind == 2, 0.2, 0.25)
    gap_hi = jnp.where(kind == 2, 0.8, 1.0)
    gaps = gap_lo + (gap_hi - gap_lo) * jax.random.uniform(ks[1], (N_EVENTS,))
    t_ev = 0.05 + 0.3 * jax.random.uniform(ks[2]) + jnp.concatenate([jnp.zeros(1), jnp.cumsum(gaps[:-1])])
    active = t_ev < horizon - 0.05
    t_next = jnp.where(jnp.concatenate([active[1:], jnp.zeros(1, bool)]), jnp.concatenate([t_ev[1:], t_ev[-1:]]), horizon)
    u = jax.random.uniform(ks[3], (N_EVENTS, 6))
    # initial level
    x0_rand = jax.random.uniform(ks[4])
    x0 = jnp.where(kind == 0, jnp.where(x0_rand < 0.5, 0.0, 1.0),
                   jnp.where(kind == 1, 0.65 + 0.35 * x0_rand, x0_rand))  # fmt: skip

    def event(carry, inp):
        t_prev, x_prev, s_prev = carry
        i, t, tn, act, uu = inp
        before = jnp.clip(x_prev + s_prev * (t - t_prev), 0.0, 1.0)
        dur_next = jnp.maximum(tn - t, 1e-3)
        # kind 0: steps
        lvl0 = jnp.where(uu[0] < 0.6, jnp.where(uu[1] < 0.5, 0.0, 1.0), uu[2])
        lvl0 = jnp.where((uu[0] < 0.6) & (jnp.abs(lvl0 - before) < 0.5), 1.0 - lvl0, lvl0)
        # kind 1: engagement / launch (odd events: touch point + ramp, even: disengaged hold)
        touch = i % 2 == 0  # the first event (i = 0) jumps to the touch point
        L = jnp.where(uu[3] < 0.2, 0.0, 0.2 + 0.5 * uu[0])
        drop = 0.05 + 0.15 * uu[1]
        ramp_dur = 0.5 + 1.5 * uu[2]
        lvl1 = jnp.where(touch, L, 0.65 + 0.35 * uu[4])
        s1 = jnp.where(touch & (L > 0), -drop / ramp_dur, 0.0)
        # kind 2: mixed
        typ = jnp.floor(3 * uu[5])
        lvl2 = jnp.where(typ == 2, before, uu[0])
        target = uu[1]
        s2 = jnp.where(typ == 0, 0.0, jnp.where(typ == 1, (uu[2] - 0.5) * 0.4 / (0.5 + 1.5 * uu[4]),
                                                (target - before) / (0.2 + 0.8 * uu[3])))  # fmt: skip
        x = jnp.where(kind == 0, lvl0, jnp.where(kind == 1, lvl1, lvl2))
        s = jnp.where(kind == 0, 0.0, jnp.where(kind == 1, s1, s2))
        # keep the segment inside [0, 1] until the next event
        s = jnp.clip(s, -x / dur_next, (1.0 - x) / dur_next)
        t_out = jnp.where(act, t, horizon + 1.0 + i)
        x = jnp.where(act, x, before)
        s = jnp.where(act, s, 0.0)
        new = (jnp.where(act, t, t_prev), jnp.where(act, x, x_prev), jnp.where(act, s, s_prev))
        return new, (t_out, x, s)

    _, (t_s, x_s, s_s) = jax.lax.scan(
        event, (jnp.zeros(()), x0, jnp.zeros(())), (jnp.arange(N_EVENTS), t_ev, t_next, active, u)
    )
    t_start = jnp.concatenate([jnp.zeros(1), t_s])
    x_start = jnp.concatenate([x0[None], x_s]) * X100
    slope = jnp.concatenate([jnp.zeros(1), s_s]) * X100
    return Reference(t_start, x_start, slope, horizon=horizon)

"""The test sequences of Section 5.6 (Figs. 5.13-5.17), exactly as MODEL.md 7 defines them.

Strokes in % of ``X100`` = 10 mm (0 % = 0 m):

* **step test**, 9 s: 0 %, steps to 100 % at 0.5 s and 4.5 s, back to 0 % at 2.5 s and 6.5 s.
* **engagement test**, 18 s: for k = 1..6 with L_k = 70, 60, 50, 40, 30, 20 %: 100 % on
  [3(k-1), 3(k-1)+1), then at 3(k-1)+1 a jump to L_k and a linear ramp to L_k - 20 % over 2 s.

A `Reference` is a piecewise-linear signal with jumps (an `equinox.Module`, so a batch of
references of the same shape vmaps): segment i starts at ``t_start[i]`` with value
``x_start[i]`` and slope ``slope[i]``. Calling it at t returns a `RefSample` (x_d and its
derivatives; the jumps carry no derivative, r2 = r3 = 0 between them). Both tests are padded to
`N_SEGMENTS` segments (the extra ones start beyond the horizon), so that they share one
compiled loop.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..validation import as_float_array as _arr
from .base import X100, RefSample

STEP_UP_TIMES = (0.5, 4.5)  # s, 0 -> 100 % (MODEL.md 7)
STEP_DOWN_TIMES = (2.5, 6.5)  # s, 100 -> 0 %
STEP_HORIZON = 9.0  # s
ENGAGE_LEVELS = (70.0, 60.0, 50.0, 40.0, 30.0, 20.0)  # % (L_1..L_6)
ENGAGE_JUMP_TIMES = tuple(3.0 * k + 1.0 for k in range(6))  # s, 1, 4, ..., 16
ENGAGE_RAMP = (2.0, 20.0)  # (duration s, descent %)
ENGAGE_HORIZON = 18.0  # s
TESTS = ("step", "engagement")

N_SEGMENTS = 12  # both tests padded to this many segments (one compiled loop for both)
_EPS_T = 1e-9  # s: a sample at a jump instant (k Ts, rounded) already sees the new segment


class Reference(eqx.Module):
    """Piecewise-linear reference with jumps.

    Attributes:
        t_start: segment start times [s], increasing, t_start[0] <= 0.
        x_start: value at each segment start [m].
        slope: slope on each segment [m/s].
        horizon: end of the test [s] (the test's duration T in (5.30); a leaf, read on the host).
    """

    t_start: Float[Array, " n"] = eqx.field(converter=_arr)
    x_start: Float[Array, " n"] = eqx.field(converter=_arr)
    slope: Float[Array, " n"] = eqx.field(converter=_arr)
    horizon: Float[Array, ""] = eqx.field(converter=_arr, default=1.0)

    def __check_init__(self):
        if not _concrete(self.t_start):
            return
        ts = np.asarray(self.t_start)
        if ts.ndim == 1 and np.any(np.diff(ts) <= 0):
            raise ValueError(f"Reference.t_start must be strictly increasing, got {ts}")
        if not np.all(np.asarray(self.horizon) > 0):
            raise ValueError(f"Reference.horizon must be > 0 s, got {np.asarray(self.horizon)}")

    def segment(self, t) -> Array:
        """The index of the segment that holds time t [s] (int; 0 before ``t_start[1]``)."""
        i = jnp.searchsorted(self.t_start, t + _EPS_T, side="right") - 1
        return jnp.clip(i, 0, self.t_start.shape[-1] - 1)

    def entry_direction(self, t) -> Array:
        """How the reference entered the segment that holds t: +1 up, -1 down, 0 neither [-].

        The sign of the jump at the segment's start, or of its slope where it starts without a
        jump (a continuous ramp); 0 on a hold entered without a jump and on the first segment
        when it is a hold. Jumps below 1 um count as none."""
        i = self.segment(t)
        prev = jnp.maximum(i - 1, 0)
        end_prev = self.x_start[prev] + self.slope[prev] * (self.t_start[i] - self.t_start[prev])
        jump = jnp.where(i > 0, self.x_start[i] - end_prev, 0.0)
        return jnp.where(jnp.abs(jump) > 1e-6, jnp.sign(jump), jnp.sign(self.slope[i]))

    def __call__(self, t) -> RefSample:
        """x_d(t) [m] and its derivatives as a `RefSample`."""
        t = jnp.asarray(t, dtype=float)
        i = self.segment(t)
        r = self.x_start[i] + self.slope[i] * (t - self.t_start[i])
        z = jnp.zeros_like(r)
        return RefSample(r=r, r1=self.slope[i] * jnp.ones_like(r), r2=z, r3=z)

    def value(self, t) -> Array:
        """x_d(t) [m] on an array of times (vectorised)."""
        t = jnp.asarray(t, dtype=float)
        i = self.segment(t)
        return self.x_start[i] + self.slope[i] * (t - self.t_start[i])

    def initial_stroke(self) -> Array:
        """x_d(0) [m]: the tests start at rest there."""
        return self.value(0.0)


def _concrete(x) -> bool:
    from ..validation import is_concrete

    return is_concrete(x)


def _padded(t, x, s, horizon) -> Reference:
    n = len(t)
    if n > N_SEGMENTS:
        raise ValueError(f"a test reference has at most {N_SEGMENTS} segments, got {n}")
    pad = N_SEGMENTS - n
    t = list(t) + [horizon + 1.0 + i for i in range(pad)]
    x = list(x) + [x[-1]] * pad
    s = list(s) + [0.0] * pad
    return Reference(np.asarray(t, float), np.asarray(x, float), np.asarray(s, float), horizon=horizon)


def step_test(x100: float = X100) -> Reference:
    """The 9 s step test: two 100 % steps (MODEL.md 7)."""
    t = [0.0, STEP_UP_TIMES[0], STEP_DOWN_TIMES[0], STEP_UP_TIMES[1], STEP_DOWN_TIMES[1]]
    x = [0.0, x100, 0.0, x100, 0.0]
    return _padded(t, x, [0.0] * 5, STEP_HORIZON)


def engagement_test(x100: float = X100) -> Reference:
    """The 18 s engagement test: six jumps from 100 % to L_k and 2 s ramps of -20 % (MODEL.md 7)."""
    dur, drop = ENGAGE_RAMP
    t, x, s = [], [], []
    for k, level in enumerate(ENGAGE_LEVELS):
        t += [3.0 * k, 3.0 * k + 1.0]
        x += [x100, level / 100.0 * x100]
        s += [0.0, -drop / 100.0 * x100 / dur]
    return _padded(t, x, s, ENGAGE_HORIZON)


def get_test(name: str, x100: float = X100) -> Reference:
    """``"step"`` or ``"engagement"``."""
    if name == "step":
        return step_test(x100)
    if name == "engagement":
        return engagement_test(x100)
    raise ValueError(f"test must be one of {TESTS}, got {name!r}")

"""The one vocabulary of smooth switches shared by all models.

Every hybrid mode of the thesis' Tables 2.2-2.6 is written with one of five functions:

| function | hard meaning | used for |
|---|---|---|
| `step(x, w)`   | ``1[x > 0]``       | mode gates: duty > 0, current > 0, valve open/closed, stop contact |
| `ramp(x, w)`   | ``max(0, x)``      | one-sided contact forces (Tables 2.4, 2.5), no reverse flow (A6) |
| `sign(x, w)`   | ``sign(x)``        | Coulomb friction (Table 2.6) |
| `smax`/`smin`  | ``max(a, b)``/``min(a, b)`` | choked-flow limit of the pressure ratio (Table 2.3) |
| `clip(x, lo, hi, w)` | ``clip(x, lo, hi)`` | flow cross-section (Table 2.4), pressure ratio (Table 2.3) |

``w`` is a width in the physical unit of ``x`` (m, A, m/s, ...). ``w=None`` selects the hard
(exact) branch, evaluated with ``jnp.where``.

The smooth versions are piecewise polynomials, *exact outside a band of width w*:

* ``step`` is the cubic smoothstep ``3t^2 - 2t^3`` on its band (C1);
* ``ramp`` is the integral of ``step`` (C2), so ``ramp' = step``;
* ``sign = 2 step - 1``; ``smax``, ``smin`` and ``clip`` are built from ``ramp``.

Why polynomials and not tanh/softplus: a softplus never reaches zero, so a closed valve would
leak (its flow area ``ramp(x)`` would be positive at rest) and a switched-off coil would keep a
fraction of the avalanche voltage. With compact support the smooth model equals the hard one
everywhere except inside the thin bands, its Jacobian is continuous (what the implicit
solvers' Newton iterations need), and the difference to the hard model vanishes with the width.

The band of ``step`` and ``ramp`` is placed with ``edge``: ``"centre"`` is ``[-w/2, w/2]``;
``"above"`` is ``[0, w]``, so that the switch is exactly off at and below zero: used for the duty
test ``md > 0``, the current test ``i > 0``, the flow area of a closed valve and the flow at
equal pressures, whose off-states sit exactly at zero.
"""

from __future__ import annotations

from typing import Literal

import jax.numpy as jnp
from jaxtyping import ArrayLike

Edge = Literal["centre", "above"]


def _band_coordinate(x, w, edge: Edge):
    """(x - lo) / w clipped to [0, 1], written with selects rather than ``jnp.clip``: same values
    (NaN stays NaN), and the derivative is a select of the tangent, where ``jnp.clip``'s max/min
    derivative (``_balanced_eq``: a select divided by a select) is a division XLA will not fuse
    into the tangents: on M0 that was 120 extra kernels per step of S(t), each launched on its
    own (docs/performance.md). The two differ only in the derivative at t = 0 and t = 1 exactly
    (1 against 1/2), where every switch built on it has a zero or branch-selected slope."""
    lo = -0.5 * w if edge == "centre" else 0.0
    t = (x - lo) / w
    return jnp.where(t < 0.0, 0.0, jnp.where(t > 1.0, 1.0, t))


def step(x: ArrayLike, w: float | None, edge: Edge = "centre"):
    """Smooth Heaviside step: 0 below the band, 1 above it, cubic (C1) inside.

    Hard (``w is None``): ``1.0 if x > 0 else 0.0``.
    """
    x = jnp.asarray(x)
    if w is None:
        return jnp.where(x > 0, 1.0, 0.0).astype(x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else float)
    t = _band_coordinate(x, w, edge)
    return t * t * (3.0 - 2.0 * t)


def ramp(x: ArrayLike, w: float | None, edge: Edge = "centre"):
    """Smooth ``max(0, x)``, exact outside its band. Hard: ``max(0, x)``.

    ``edge="centre"``: band ``[-w/2, w/2]``, the integral of ``step(., w)`` (C2), so
    ``ramp' = step``; ``ramp(0) = 3w/32``.
    ``edge="above"``: band ``[0, w]``, ``w (2 s^2 - s^3)`` with ``s = x/w`` (C1, monotone,
    ``0 <= ramp <= max(0, x)``): exactly 0 for ``x <= 0``, for quantities that must vanish there
    (a closed valve's flow area, the flow at equal pressures).
    """
    x = jnp.asarray(x)
    if w is None:
        return jnp.maximum(x, 0.0)
    t = _band_coordinate(x, w, edge)
    if edge == "above":
        return jnp.where(x >= w, x, w * t * t * (2.0 - t))
    inside = w * (t**3 - 0.5 * t**4)
    return jnp.where(x >= 0.5 * w, x, inside)


def sign(x: ArrayLike, w: float | None):
    """Smooth sign: -1 below the band ``[-w/2, w/2]``, +1 above it. Hard: ``sign(x)`` (0 at 0)."""
    x = jnp.asarray(x)
    if w is None:
        return jnp.sign(x)
    return 2.0 * step(x, w) - 1.0


def smax(a: ArrayLike, b: ArrayLike, w: float | None):
    """Smooth ``max(a, b)`` = ``b + ramp(a - b)``; exact when ``|a - b| >= w/2``."""
    return jnp.asarray(b) + ramp(jnp.asarray(a) - b, w)


def smin(a: ArrayLike, b: ArrayLike, w: float | None):
    """Smooth ``min(a, b)`` = ``a - ramp(a - b)``; exact when ``|a - b| >= w/2``."""
    return jnp.asarray(a) - ramp(jnp.asarray(a) - b, w)


def clip(x: ArrayLike, lo: ArrayLike, hi: ArrayLike, w: float | None, lo_edge: Edge = "centre"):
    """Smooth ``clip(x, lo, hi)`` = ``lo + ramp(x - lo) - ramp(x - hi)``.

    Exact outside the two bands around ``lo`` and ``hi``; requires ``hi - lo >= w``. With
    ``lo_edge="above"`` the lower band is ``[lo, lo + w]``, so ``clip == lo`` exactly for ``x <= lo``.
    """
    x = jnp.asarray(x)
    if w is None:
        return jnp.clip(x, lo, hi)
    return lo + ramp(x - lo, w, lo_edge) - ramp(x - hi, w)

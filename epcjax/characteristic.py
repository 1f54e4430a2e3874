"""The clutch load characteristic Fl(x_pst), a replaceable component (Fig. 2.6, MODEL.md 2).

Three implementations, all differentiable in ``x`` and in their coefficients/knot values:

* `PchipTable` - a C1 monotone-preserving piecewise cubic (PCHIP, Fritsch-Butland slopes, via
  ``interpax.interp1d(method="monotonic")``) through a knot table, extrapolated linearly with the
  end slopes. `PchipTable.default()` is the canonical table of MODEL.md (the default of M0);
  build one from measured data with ``PchipTable(x_knots, F_knots)``.
* `CubicFl2` - the third-order polynomial Fl2 of M1/M2 (helper spring merged in, M1A7).

Each characteristic says whether it already contains the helper spring (``merged``). Every
model asks for ``Fl2(x) = Fl(x) - c_hsp (x_hsp0 - x)`` through `load_force_fl2`, so any
characteristic works with any model: M0 with the cubic, M1/M2 with the table.

``scale`` multiplies the whole characteristic (a leaf: domain randomisation, sensitivity).
"""

from __future__ import annotations

import equinox as eqx
import interpax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .validation import as_float_array as _arr
from .validation import check_finite, check_positive, is_concrete

# MODEL.md 2: the canonical knot table of Fl(x) [x in mm, Fl in N].
CANONICAL_X_MM = (0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.071, 7.0, 10.0, 11.0, 12.0, 13.5, 15.43, 17.5, 20.0, 22.0)
CANONICAL_F_N = (
    600.0, 1900.0, 2950.0, 3750.0, 4300.0, 4650.0, 4849.34, 4856.2507,
    4700.0, 4950.0, 5400.0, 6200.0, 7256.0, 8350.0, 9350.0, 9950.0,
)  # fmt: skip

# MODEL.md 2: Fl2(x) = c1 x + c2 x^2 + c3 x^3 [x in m, N].
CUBIC_FL2 = (1.757567057e6, -2.321384456e8, 9.813212706e9)

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(64)


class LoadCharacteristic(eqx.Module):
    """Base class: ``force(x)`` [N] at piston stroke ``x`` [m]; ``merged`` tells whether the
    helper spring ``c_hsp (x_hsp0 - x)`` is already subtracted (then ``force`` is Fl2)."""

    def force(self, x):
        raise NotImplementedError

    def slope(self, x):
        """d force / dx [N/m]."""
        import jax

        return jnp.vectorize(jax.grad(lambda xx: self.force(xx)))(jnp.asarray(x, dtype=float))

    def potential(self, x):
        """Antiderivative ``int_0^x force(s) ds`` [J] (Gauss-Legendre, 64 nodes, by default)."""
        x = jnp.asarray(x, dtype=float)
        s = 0.5 * x[..., None] * (_GL_NODES + 1.0)
        return 0.5 * x * jnp.sum(_GL_WEIGHTS * self.force(s), axis=-1)

    @property
    def merged(self) -> bool:
        raise NotImplementedError


class PchipTable(LoadCharacteristic):
    """Fl(x) through knots, C1 monotone-preserving piecewise cubic, linear outside the table.

    Attributes:
        x_knots: strictly increasing strokes [m], at least 3.
        F_knots: forces at the knots [N].
        scale: factor on the whole characteristic [-].
        is_fl2: the table is Fl2 (helper spring merged) rather than Fl (static).
    """

    x_knots: Float[Array, " n"] = eqx.field(converter=_arr)
    F_knots: Float[Array, " n"] = eqx.field(converter=_arr)
    scale: Float[Array, ""] = eqx.field(converter=_arr, default=1.0)
    is_fl2: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        name = type(self).__name__
        check_finite(name, "x_knots", self.x_knots)
        check_finite(name, "F_knots", self.F_knots)
        check_positive(name, "scale", self.scale)
        if self.x_knots.ndim != 1 or self.x_knots.shape != self.F_knots.shape[-1:]:
            raise ValueError(
                f"{name}: x_knots {self.x_knots.shape} and F_knots {self.F_knots.shape} must be "
                "1-d of the same length"
            )
        if self.x_knots.shape[0] < 3:
            raise ValueError(f"{name}: need at least 3 knots, got {self.x_knots.shape[0]}")
        if is_concrete(self.x_knots) and not np.all(np.diff(np.asarray(self.x_knots)) > 0):
            raise ValueError(f"{name}.x_knots must be strictly increasing, got {np.asarray(self.x_knots)}")

    @classmethod
    def default(cls) -> "PchipTable":
        """The canonical table of MODEL.md 2 (Fl, helper spring separate)."""
        return cls(np.asarray(CANONICAL_X_MM) * 1e-3, np.asarray(CANONICAL_F_N))

    @property
    def merged(self) -> bool:
        return self.is_fl2

    def _pchip(self, xq, derivative=0):
        return interpax.interp1d(xq, self.x_knots, self.F_knots, method="monotonic", derivative=derivative)

    def force(self, x):
        x = jnp.asarray(x, dtype=float)
        x0, xn = self.x_knots[0], self.x_knots[-1]
        ends = jnp.stack([x0, xn])
        f_end = self._pchip(ends)
        s_end = self._pchip(ends, derivative=1)
        # clamped with where, not jnp.clip (whose derivative is 1/2 at a tie: half the slope at the end knots)
        flat = jnp.where(x < x0, x0, jnp.where(x > xn, xn, x)).reshape(-1)
        inner = self._pchip(flat).reshape(x.shape)
        below = f_end[0] + s_end[0] * (x - x0)
        above = f_end[1] + s_end[1] * (x - xn)
        return self.scale * jnp.where(x < x0, below, jnp.where(x > xn, above, inner))

    def potential(self, x):
        """Antiderivative ``int_0^x force(s) ds`` [J], exact (`FastPchip.potential`)."""
        return self.precomputed().potential(x)

    def precomputed(self) -> "FastPchip":
        """The same characteristic with its Hermite coefficients computed once (`FastPchip`)."""
        return FastPchip.of(self)


class FastPchip(LoadCharacteristic):
    """`PchipTable` with its per-interval Hermite coefficients computed once (`PchipTable.precomputed`).

    The same piecewise cubic (interpax's own knot slopes: identical values, differentiable in the
    knot values) with a branchless cell lookup instead of a binary search: for loops that evaluate
    the load many times per parameter value (the fused solver loop).

    ``coef[j] = (c0, c1, c2, c3)``: Fl = c0 + c1 s + c2 s^2 + c3 s^3 with s = (x - x_j) / (x_{j+1} - x_j).
    """

    x_knots: Float[Array, " n"]
    coef: Float[Array, "n1 4"]
    f_end: Float[Array, " 2"]
    s_end: Float[Array, " 2"]
    scale: Float[Array, ""]
    is_fl2: bool = eqx.field(static=True, default=False)

    @classmethod
    def of(cls, table: PchipTable) -> "FastPchip":
        x, F = table.x_knots, table.F_knots
        d = interpax.approx_df(x, F, "monotonic", 0)  # the knot slopes interpax itself uses
        dx = x[1:] - x[:-1]
        f0, f1, d0, d1 = F[:-1], F[1:], d[:-1] * dx, d[1:] * dx
        coef = jnp.stack([f0, d0, 3.0 * (f1 - f0) - 2.0 * d0 - d1, 2.0 * (f0 - f1) + d0 + d1], axis=-1)
        return cls(x, coef, jnp.stack([F[0], F[-1]]), jnp.stack([d[0], d[-1]]), table.scale, table.is_fl2)

    @property
    def merged(self) -> bool:
        return self.is_fl2

    def _cell(self, x):
        """One-hot weights (..., n - 1) of the cell j of x (the interior knots <= x, so x below the
        table is in cell 0 and above it in the last): a cell's values are then weighted sums,
        exact (one weight 1, the others 0). Why not an index: under vmap over per-lane tables an
        index is a gather per lane, which XLA's CPU backend runs element by element; the sums
        vectorise (the load force 0.31 against 0.12 us per lane-evaluation of the M0 chamber
        right-hand side at 64 lanes, docs/performance.md)."""
        n = self.x_knots.shape[-1]
        j = jnp.sum(x[..., None] >= self.x_knots[1:-1], axis=-1)  # 0..n-2, no search loop
        return (j[..., None] == jnp.arange(n - 1)).astype(x.dtype)

    def force(self, x):
        x = jnp.asarray(x, dtype=float)
        xk = self.x_knots
        w = self._cell(x)
        x0, x1 = jnp.sum(w * xk[:-1], axis=-1), jnp.sum(w * xk[1:], axis=-1)
        # no clip of x: jnp.clip's derivative is 1/2 at a tie, which would halve the slope at the
        # end knots; outside the table this branch is finite and not selected
        s = (x - x0) / (x1 - x0)
        c = jnp.sum(w[..., None] * self.coef, axis=-2)
        inner = c[..., 0] + s * (c[..., 1] + s * (c[..., 2] + s * c[..., 3]))
        below = self.f_end[0] + self.s_end[0] * (x - xk[0])
        above = self.f_end[1] + self.s_end[1] * (x - xk[-1])
        return self.scale * jnp.where(x < xk[0], below, jnp.where(x > xk[-1], above, inner))

    def _antiderivative(self, x):
        """``int_{x_0}^x force(s) ds / scale`` [J], each cell's cubic integrated in closed form."""
        xk, c = self.x_knots, self.coef
        dx = xk[1:] - xk[:-1]
        # full cells: dx int_0^1 (c0 + c1 s + c2 s^2 + c3 s^3) ds
        cells = dx * (c[:, 0] + c[:, 1] / 2.0 + c[:, 2] / 3.0 + c[:, 3] / 4.0)
        before = jnp.concatenate([jnp.zeros(1, cells.dtype), jnp.cumsum(cells)])  # int up to x_j
        w = self._cell(x)
        dx_j = jnp.sum(w * dx, axis=-1)
        s = (x - jnp.sum(w * xk[:-1], axis=-1)) / dx_j  # unclipped, as in `force`
        cj = jnp.sum(w[..., None] * c, axis=-2)
        part = dx_j * s * (cj[..., 0] + s * (cj[..., 1] / 2.0 + s * (cj[..., 2] / 3.0 + s * cj[..., 3] / 4.0)))
        inner = jnp.sum(w * before[:-1], axis=-1) + part
        lo, hi = x - xk[0], x - xk[-1]
        below = lo * (self.f_end[0] + 0.5 * self.s_end[0] * lo)
        above = before[-1] + hi * (self.f_end[1] + 0.5 * self.s_end[1] * hi)
        return jnp.where(x < xk[0], below, jnp.where(x > xk[-1], above, inner))

    def potential(self, x):
        """Antiderivative ``int_0^x force(s) ds`` [J] in closed form (the cells' cubics and the
        linear ends integrated exactly): its x-derivative is the force to rounding, which the
        energy function's dV/dt (4.26) relies on."""
        x = jnp.asarray(x, dtype=float)
        return self.scale * (self._antiderivative(x) - self._antiderivative(jnp.zeros_like(x)))


class CubicFl2(LoadCharacteristic):
    """Fl2(x) = scale (c1 x + c2 x^2 + c3 x^3), the M1/M2 characteristic (helper spring merged).

    Attributes:
        c1 [N/m], c2 [N/m^2], c3 [N/m^3], scale [-].
    """

    c1: Float[Array, ""] = eqx.field(converter=_arr, default=CUBIC_FL2[0])
    c2: Float[Array, ""] = eqx.field(converter=_arr, default=CUBIC_FL2[1])
    c3: Float[Array, ""] = eqx.field(converter=_arr, default=CUBIC_FL2[2])
    scale: Float[Array, ""] = eqx.field(converter=_arr, default=1.0)

    def __check_init__(self):
        name = type(self).__name__
        for f in ("c1", "c2", "c3"):
            check_finite(name, f, getattr(self, f))
        check_positive(name, "scale", self.scale)

    @property
    def merged(self) -> bool:
        return True

    def force(self, x):
        x = jnp.asarray(x, dtype=float)
        return self.scale * (self.c1 * x + self.c2 * x**2 + self.c3 * x**3)

    def slope(self, x):
        x = jnp.asarray(x, dtype=float)
        return self.scale * (self.c1 + 2.0 * self.c2 * x + 3.0 * self.c3 * x**2)

    def potential(self, x):
        x = jnp.asarray(x, dtype=float)
        return self.scale * (self.c1 * x**2 / 2 + self.c2 * x**3 / 3 + self.c3 * x**4 / 4)


def load_force_fl2(load: LoadCharacteristic, c_hsp: ArrayLike, x_hsp0: ArrayLike, x_pst: ArrayLike):
    """Fl2(x) = Fl(x) - c_hsp (x_hsp0 - x) [N] (M1A7), whatever the characteristic holds.

    In (2.65) the helper spring force ``c_hsp (x_hsp0 - x)`` and ``-Fl(x)`` appear together, so
    ``-Fl2`` is the whole spring force on the piston in every model.
    """
    F = load.force(x_pst)
    if load.merged:
        return F
    return F - c_hsp * (x_hsp0 - x_pst)


def load_potential_fl2(load: LoadCharacteristic, c_hsp, x_hsp0, x_pst):
    """int_0^x Fl2(s) ds [J], the spring potential of the energy function (4.26)."""
    P = load.potential(x_pst)
    if load.merged:
        return P
    return P - c_hsp * (x_hsp0 * x_pst - 0.5 * x_pst**2)

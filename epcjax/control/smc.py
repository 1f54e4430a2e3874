"""Sliding mode position control (Section 5.3.3), (5.16)-(5.19), on the normal form (B.16)-(B.20).

With the tracking errors e = x - x_d, e' = v - x_d', e'' = a - x_d'' the sliding variable is

    s = e'' + 2 lambda e' + lambda^2 dz(e)                               (5.16)  [m/s^2]

with dz the dead zone of width ``e_band`` on the position error (dz(e) = e for ``e_band`` = 0,
the thesis' surface). On M0 a band of 1 % of X100 (R4 allows a 3 % steady-state error) stops
the controller from chasing the last 0.1 mm through the piston's static-friction band, which
otherwise costs a valve pulse every period (R7) and leaves the piston at the edge of the band
(docs/control.md, "SMC on M0").

and the control (a mass flow [kg/s])

    full:        u = u_eq - k sat(s / Phi),
                 u_eq = (-b(z) + x_d''' - 2 lambda e'' - lambda^2 e') / a(z)   (5.18), (5.19)
    simplified:  u = -k sat(s / Phi)                                     (Section 5.3.3, ``full=False``)

sat(.) is the unit saturation (slope 1 inside +/-1, the boundary layer Phi of (5.13)). The
output is then saturated to [sigma_min(p), sigma_max(p)] (2.28).

Inside the boundary layer the simplified law is linear, u = -(k/Phi) s, and around a rest state
(b ~ -a2 z2 - a1 z3, (4.18)-(4.21)) the closed loop has the characteristic polynomial
s^3 + (a1 + G) s^2 + (a2 + 2 lambda G) s + lambda^2 G with G = a k / Phi [1/s]: two roots tend to
-lambda and one to -G as G grows. `linear_poles` returns these roots; the sample time bounds G.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..models import M2, make_model
from .base import Command, Estimate, Measurement, PositionController, RefSample, flow_limits
from .normal_form import a_of_z, b_of_z

# Tuned values (docs/control.md, "SMC tuning"): lambda [1/s], k [kg/s], Phi [m/s^2].
# Phi = a* k / G with the boundary-layer loop gain G [1/s] and a* = 2.9147e5 m/s^3 per kg/s.
SMC_DEFAULT = dict(lam=150.0, k=0.05, phi=0.05 * 2.9147e5 / 200.0)  # M2 (SMC)
SMC_M0 = dict(SMC_DEFAULT, e_band=1e-4)  # M0 (SMC1-SMC4): 1 % dead band on the position error


def _leaf(v):
    return jnp.asarray(v, dtype=float)


def sat(x):
    """Unit saturation: x clipped to [-1, 1] (slope 1 inside)."""
    return jnp.clip(x, -1.0, 1.0)


class SlidingMode(PositionController):
    """SMC (5.16)-(5.19): u = w_eq u_eq - k sat(s/Phi); ``w_eq = 1`` is the full law (5.19),
    ``w_eq = 0`` the simplified u = -k sat(s/Phi) the thesis selects (a leaf: both share a
    compiled loop and vmap together).

    Attributes:
        model: the design model (M2 with nominal parameters).
        lam: surface bandwidth lambda > 0 [1/s]; k: switching gain > 0 [kg/s];
        phi: boundary-layer width Phi > 0 [m/s^2]; w_eq: weight of u_eq (0 or 1) [-];
        e_band: dead zone on the position error >= 0 [m].
    """

    model: M2 = eqx.field(default_factory=lambda: make_model("m2"))
    lam: Float[Array, ""] = eqx.field(converter=_leaf, default=SMC_DEFAULT["lam"])
    k: Float[Array, ""] = eqx.field(converter=_leaf, default=SMC_DEFAULT["k"])
    phi: Float[Array, ""] = eqx.field(converter=_leaf, default=SMC_DEFAULT["phi"])
    w_eq: Float[Array, ""] = eqx.field(converter=_leaf, default=0.0)
    e_band: Float[Array, ""] = eqx.field(converter=_leaf, default=0.0)

    @classmethod
    def full_law(cls, **kw) -> "SlidingMode":
        """The full law with u_eq (5.18)-(5.19)."""
        return cls(w_eq=1.0, **kw)

    def __check_init__(self):
        from ..validation import check_positive

        check_positive("SlidingMode", "lam", self.lam, "1/s")
        check_positive("SlidingMode", "k", self.k, "kg/s")
        check_positive("SlidingMode", "phi", self.phi, "m/s^2")
        from ..validation import check_nonnegative

        check_nonnegative("SlidingMode", "e_band", self.e_band, "m")

    def init(self, est: Estimate, ref: RefSample) -> Array:
        return jnp.zeros(())

    def surface(self, est: Estimate, ref: RefSample):
        """s (5.16) [m/s^2] and the errors (e, e', e'')."""
        e0, e1, e2 = est.x - ref.r, est.v - ref.r1, est.a - ref.r2
        dz = e0 - jnp.clip(e0, -self.e_band, self.e_band)
        return e2 + 2.0 * self.lam * e1 + self.lam**2 * dz, (e0, e1, e2)

    def equivalent_control(self, est: Estimate, ref: RefSample):
        """u_eq (5.18) [kg/s] on the design model's b(z), a(z) (B.19)-(B.20)."""
        _, (e0, e1, e2) = self.surface(est, ref)
        z = est.z
        return (-b_of_z(self.model, z) + ref.r3 - 2.0 * self.lam * e2 - self.lam**2 * e1) / a_of_z(self.model, z)

    def __call__(self, state, est: Estimate, ref: RefSample, meas: Measurement, Ts):
        s, _ = self.surface(est, ref)
        u = -self.k * sat(s / self.phi) + self.w_eq * self.equivalent_control(est, ref)  # (5.19), sgn -> sat
        lo, hi = flow_limits(self.model, meas.p_ch, meas.p_sup)
        return Command(sigma_raw=u, sigma=jnp.clip(u, lo, hi), sigma_min=lo, sigma_max=hi, s=s), state

    def linear_poles(self, x_op=None) -> np.ndarray:
        """Roots of the boundary-layer closed loop of the simplified law around a rest state
        (see the module docstring), with a1, a2 of (4.18)-(4.21) at ``x_op`` (default x*)."""
        from .lq import linearise

        A, B = linearise(self.model, x_op)
        ol = np.poly(A)  # lambda^3 + a1 lambda^2 + a2 lambda + a3 (4.18)-(4.21)
        G = float(B[0, 0] * A[1, 0]) * float(self.k) / float(self.phi)  # a(x) k / Phi
        lam = float(self.lam)
        cl = ol + G * np.array([0.0, 1.0, 2.0 * lam, lam**2])
        return np.roots(cl)

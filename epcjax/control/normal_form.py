"""The normal form of M2 (Appendix B.2) and the Lie derivatives of the exact linearisation (B.3).

With z = Phi(x) = [x_pst, v_pst, a_pst] (B.8)-(B.10) the control-oriented model M2 reads
z1' = z2, z2' = z3, z3' = b(z) + a(z) sigma_v (B.16)-(B.18), where, in the original
coordinates x = [p_ch, v_pst, x_pst],

    b = L_f^3 h(x) = -A^2 p v / (V m) - k [A (p - p_amb) - k v - Fl2(x)] / m^2 - v Fl2'(x) / m   (B.22)
    a = L_g L_f^2 h(x) = R T_amb A / (V m)                                                       (4.33)

(V = V_d + A x). `from_normal` is the inverse map (B.13)-(B.15); `b_of_z`, `a_of_z` are
(B.19)-(B.20). Every function takes the controller's design model (an `M2`) and is pure.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..characteristic import load_force_fl2
from ..models import M2


def _fl2(model: M2, x):
    p = model.params
    return load_force_fl2(p.load, p.piston.c_hsp, p.piston.x_hsp0, x)


def fl2_slope(model: M2, x):
    """dFl2/dx [N/m] at stroke x [m]."""
    return jnp.vectorize(jax.grad(lambda xx: _fl2(model, xx)))(jnp.asarray(x, dtype=float))


def to_normal(model: M2, x) -> jnp.ndarray:
    """z = [x_pst, v_pst, a_pst] (B.8)-(B.10) from x = [p_ch, v_pst, x_pst]."""
    return jnp.stack([x[2], x[1], model.f(x)[1]])


def from_normal(model: M2, z) -> jnp.ndarray:
    """x = [p_ch, v_pst, x_pst] from z (B.13)-(B.15): p = p_amb + (m a + k v + Fl2(x)) / A."""
    pp = model.params
    pi = pp.piston
    p_ch = pp.disturbances.p_amb + (pi.m_pst * z[2] + pi.k_pst * z[1] + _fl2(model, z[0])) / pi.A_pst
    return jnp.stack([p_ch, z[1], z[0]])


def lie_b(model: M2, x):
    """L_f^3 h(x) [m/s^3] (B.22)."""
    pp = model.params
    pi = pp.piston
    p_ch, v, xx = x[0], x[1], x[2]
    V = pp.chamber.V_d + pi.A_pst * xx
    F = pi.A_pst * (p_ch - pp.disturbances.p_amb) - pi.k_pst * v - _fl2(model, xx)
    return (-pi.A_pst**2 * p_ch * v / (V * pi.m_pst) - pi.k_pst * F / pi.m_pst**2
            - v * fl2_slope(model, xx) / pi.m_pst)  # fmt: skip


def lie_a(model: M2, x):
    """L_g L_f^2 h(x) [m/s^3 per kg/s] (4.33): R T_amb A_pst / (V m_pst)."""
    pp = model.params
    pi = pp.piston
    V = pp.chamber.V_d + pi.A_pst * x[2]
    return pp.constants.R * pp.disturbances.T_amb * pi.A_pst / (V * pi.m_pst)


def b_of_z(model: M2, z):
    """b(z) (B.19) [m/s^3]."""
    pp = model.params
    pi = pp.piston
    V = pp.chamber.V_d + z[0] * pi.A_pst
    fl2 = _fl2(model, z[0])
    return (-z[1] * fl2_slope(model, z[0]) / pi.m_pst - pi.k_pst * z[2] / pi.m_pst
            - pi.A_pst * (pi.m_pst * z[2] + pi.A_pst * pp.disturbances.p_amb + pi.k_pst * z[1] + fl2) * z[1]
            / (V * pi.m_pst))  # fmt: skip


def a_of_z(model: M2, z):
    """a(z) (B.20) [m/s^3 per kg/s]."""
    return lie_a(model, jnp.stack([0.0 * z[0], z[1], z[0]]))


def lie_derivatives_autodiff(model: M2, x):
    """(L_f^3 h, L_g L_f^2 h) by automatic differentiation of M2.f, M2.g (a check of (B.22), (4.33))."""
    h = lambda y: y[2]  # noqa: E731
    Lf = lambda fn: (lambda y: jnp.dot(jax.grad(fn)(y), model.f(y)))  # noqa: E731
    Lf2 = Lf(Lf(h))
    Lf3 = Lf(Lf2)
    LgLf2 = jnp.dot(jax.grad(Lf2)(x), model.g(x))
    return Lf3(x), LgLf2

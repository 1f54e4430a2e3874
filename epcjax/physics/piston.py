"""Piston forces and acceleration (2.29)-(2.31), (2.65), Tables 2.5-2.6, M1's friction (3.5)."""

from __future__ import annotations

import jax.numpy as jnp

from ..params import Piston
from ..smoothing import Smoothing
from ..switches import ramp, sign, step


def pressure_force(p_ch, p_amb, piston: Piston):
    """F_pch = (p_ch - p_amb) A_pst [N] (2.29)."""
    return (p_ch - p_amb) * piston.A_pst


def friction_level(p_ch, p_amb, piston: Piston):
    """Coulomb friction level F_c = mu_pst (p_ch - p_amb) A_pst [N] (Section 2.5.3, A16)."""
    return piston.mu_pst * pressure_force(p_ch, p_amb, piston)


def coulomb_friction(p_ch, p_amb, v_pst, piston: Piston, sm: Smoothing):
    """F_fr = mu_pst (p_ch - p_amb) A_pst sign(v_pst) [N], Table 2.6 (HM12)."""
    return friction_level(p_ch, p_amb, piston) * sign(v_pst, sm.w("v_pst"))


def sigmoid_friction(p_ch, p_amb, v_pst, piston: Piston):
    """M1's friction mu_pst (p_ch - p_amb) A_pst tanh(u_fr v / 2) [N] (3.5).

    The printed sigmoid 2/(1 - exp(-u_fr v)) - 1 is a typo for 2/(1 + exp(-u_fr v)) - 1,
    which equals tanh(u_fr v / 2) (MODEL.md 4).
    """
    return friction_level(p_ch, p_amb, piston) * jnp.tanh(0.5 * piston.u_fr * v_pst)


def limit_force(x_pst, v_pst, piston: Piston, sm: Smoothing):
    """F_lim,pst [N], Table 2.5 with the contact damping k_cpst (MODEL.md 3).

    min(0, c_pst (x - x_lim1) + k_cpst v) below x_lim1_pst, max(0, c_pst (x - x_lim2) + k_cpst v)
    above x_lim2_pst, 0 between (HM11).
    """
    w = sm.w("x_pst")
    wf = None if w is None else w * piston.c_pst
    lo = (1.0 - step(x_pst - piston.x_lim1_pst, w)) * -ramp(
        -(piston.c_pst * (x_pst - piston.x_lim1_pst) + piston.k_cpst * v_pst), wf
    )
    hi = step(x_pst - piston.x_lim2_pst, w) * ramp(
        piston.c_pst * (x_pst - piston.x_lim2_pst) + piston.k_cpst * v_pst, wf
    )
    return lo + hi


def applied_force(p_ch, p_amb, v_pst, fl2, limit, piston: Piston):
    """Every force on the piston but friction [N], the bracket of (2.10)/(2.65) without F_fr:

    (p_ch - p_amb) A_pst + c_hsp (x_hsp0 - x) - k_pst v - F_lim,pst - Fl(x), with the two spring
    terms merged into -Fl2(x) (``fl2``, see `load_force_fl2`).
    """
    return pressure_force(p_ch, p_amb, piston) - fl2 - piston.k_pst * v_pst - limit


def acceleration(applied, friction, piston: Piston):
    """dv_pst/dt = (F_applied - F_fr) / m_pst [m/s^2] (2.11), (2.65)."""
    return (applied - friction) / piston.m_pst

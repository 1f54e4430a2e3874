"""Isentropic orifice flow (2.28) with the flow modes of Table 2.3."""

from __future__ import annotations

import jax.numpy as jnp

from ..smoothing import Smoothing
from ..switches import ramp, smax


def critical_ratio(kappa):
    """Pi_crit = (2 / (kappa + 1))^(kappa / (kappa - 1)) (2.45); 0.5283 for air."""
    return (2.0 / (kappa + 1.0)) ** (kappa / (kappa - 1.0))


def _safe_sqrt(y):
    # sqrt with a zero (not infinite) derivative at y = 0 and no NaN below it: the flow of
    # (2.28) vanishes like sqrt(1 - Pi) as the pressures equalise.
    positive = y > 0.0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, y, 1.0)), 0.0)


def psi(Pi, kappa, sm: Smoothing):
    """Flow function Psi(Pi) = sqrt(2 kappa/(kappa-1) (Pi^(2/kappa) - Pi^((kappa+1)/kappa))).

    Pi is clipped to [Pi_crit, 1] (Table 2.3: HM5,2/HM6,2 choked flow below Pi_crit; A6: no
    reverse flow above 1). Psi is maximal at Pi_crit, so the choke clip is C1 even when hard.
    The smooth upper clip has its band below 1 (``1 - ramp(1 - Pi, edge="above")``): the flow
    is exactly 0 at equal pressures, and Psi stays Lipschitz as Pi -> 1 (linear there, like a
    laminar orifice, instead of the infinite slope of sqrt(1 - Pi)).
    """
    w = sm.w("Pi")
    below_one = 1.0 - ramp(1.0 - Pi, w, edge="above")  # HM: Pi <= 1 (A6)
    Pi_c = smax(below_one, critical_ratio(kappa), w)  # HM5,2 / HM6,2: choked
    # Pi^(2/kappa) - Pi^((kappa+1)/kappa) = q (q - Pi) with q = Pi^(1/kappa): one pow instead of two
    # (a pow is most of the cost of a chamber right-hand side; equal to rounding)
    q = Pi_c ** (1.0 / kappa)
    y = 2.0 * kappa / (kappa - 1.0) * (q * (q - Pi_c))
    return _safe_sqrt(y)


def orifice_flow(A_eff, p_up, rho_up, p_down, kappa, sm: Smoothing):
    """Mass flow sigma = A_eff sqrt(p_up rho_up) Psi(p_down / p_up) [kg/s] (2.28).

    Written with the upstream density rho_up [kg/m^3]: for the load valves rho = p_sup/(R T_sup)
    gives (2.67), p_sup Psi / sqrt(R T_sup); for the exhaust valves rho = m_ch / V gives (2.68),
    sqrt(p_ch m_ch / V) Psi. A_eff = alpha A(x) [m^2].
    """
    # _safe_sqrt: the same for physical (positive) p_up rho_up; a solver's trial stage with a
    # negative pressure or mass gets no flow instead of NaN, whose derivative would turn a
    # rejected step's zero cotangent into NaN in reverse mode (0 * NaN).
    # The ratio's denominator is kept >= 1 Pa for the same reason (p_down / p_up overflows as
    # p_up -> 0): any physical downstream pressure exceeds 1 Pa, so Psi = 0 there either way.
    return A_eff * _safe_sqrt(p_up * rho_up) * psi(p_down / jnp.maximum(p_up, 1.0), kappa, sm)

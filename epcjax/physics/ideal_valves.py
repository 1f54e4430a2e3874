"""Ideal (instantaneous, isothermal) valves of M1 and M2: (3.9), (3.12)-(3.13), (3.17)."""

from __future__ import annotations

import jax.numpy as jnp

from ..params import Params
from ..smoothing import Smoothing
from .flow import orifice_flow


def xi_load(p_ch, params: Params, sm: Smoothing):
    """xi_l = p_sup Psi(p_ch / p_sup) / sqrt(R T_amb) [kg/(m^2 s)] (3.12), supply at T_amb (M1A2)."""
    d, c = params.disturbances, params.constants
    return orifice_flow(1.0, d.p_sup, d.p_sup / (c.R * d.T_amb), p_ch, c.kappa, sm)


def xi_exhaust(p_ch, params: Params, sm: Smoothing):
    """xi_e = p_ch Psi(p_amb / p_ch) / sqrt(R T_amb) [kg/(m^2 s)] (3.13)."""
    d, c = params.disturbances, params.constants
    return orifice_flow(1.0, p_ch, p_ch / (c.R * d.T_amb), d.p_amb, c.kappa, sm)


def ideal_valve_flows(md, p_ch, params: Params, sm: Smoothing):
    """(sigma_in, sigma_out) [kg/s] of the four ideal valves with duties md = [sl, bl, se, be].

    sigma_in = (md_sl A_eff,s + md_bl A_eff,b) xi_l, sigma_out = (md_se A_eff,s + md_be A_eff,b) xi_e
    (3.9), (3.17); M1 scales the flow with the duty (an ideal proportional valve).
    """
    md = jnp.asarray(md)
    A_s, A_b = params.small.A_eff, params.big.A_eff
    sigma_in = (md[..., 0] * A_s + md[..., 1] * A_b) * xi_load(p_ch, params, sm)
    sigma_out = (md[..., 2] * A_s + md[..., 3] * A_b) * xi_exhaust(p_ch, params, sm)
    return sigma_in, sigma_out


def mass_flow_limits(p_ch, params: Params, sm: Smoothing):
    """(sigma_min, sigma_max) [kg/s] with all valves of a direction fully open (Section 5.3.2).

    sigma_max(p) = (A_eff,s + A_eff,b) xi_l(p), sigma_min(p) = -(A_eff,s + A_eff,b) xi_e(p).
    """
    A = params.small.A_eff + params.big.A_eff
    return -A * xi_exhaust(p_ch, params, sm), A * xi_load(p_ch, params, sm)

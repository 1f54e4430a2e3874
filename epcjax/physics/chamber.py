"""Chamber gas: volume, temperature, mass and pressure balances (2.23)-(2.27), (2.63)-(2.64)."""

from __future__ import annotations


def volume(x_pst, V_d, A_pst):
    """V = V_d + A_pst x_pst [m^3] (2.23)."""
    return V_d + A_pst * x_pst


def temperature(p_ch, V, m_ch, R):
    """T_ch = p_ch V / (m_ch R) [K] (2.25)."""
    return p_ch * V / (m_ch * R)


def mass_rate(sigma_in, sigma_out):
    """dm_ch/dt = sigma_sl + sigma_bl - sigma_se - sigma_be [kg/s] (2.2), (2.63)."""
    return sigma_in - sigma_out


def pressure_rate(p_ch, m_ch, V, v_pst, sigma_in, sigma_out, T_sup, T_amb, kappa, R, k_ht, A_ht, A_pst):
    """dp_ch/dt [Pa/s] of the polytropic chamber with heat transfer (2.8), (2.26)-(2.27), (2.64).

    kappa R T_sup sigma_in / V - kappa p_ch sigma_out / m_ch - (kappa-1) k_ht A_ht (T_ch - T_amb) / V
    - kappa p_ch v_pst A_pst / V.
    """
    T_ch = temperature(p_ch, V, m_ch, R)
    return (
        kappa * R * T_sup * sigma_in / V
        - kappa * p_ch * sigma_out / m_ch
        - (kappa - 1.0) * k_ht * A_ht * (T_ch - T_amb) / V
        - kappa * p_ch * v_pst * A_pst / V
    )


def pressure_rate_isothermal(p_ch, V, v_pst, sigma_net, T_amb, R, A_pst):
    """dp_ch/dt [Pa/s] of the isothermal chamber (M1A2): R T_amb sigma_net / V - p v A_pst / V.

    (3.9) with sigma_net the ideal-valve mass flow (3.17); in M2 the same line reads
    f1 + g1 u with (3.19), (3.22).
    """
    return R * T_amb * sigma_net / V - p_ch * v_pst * A_pst / V

"""Solenoid magnet valve: coil current, magnetic force, armature, stroke modes (Table 2.4)."""

from __future__ import annotations

import math

import jax.numpy as jnp

from ..params import Valve
from ..smoothing import Smoothing
from ..switches import clip, ramp, smin, step


def _force_width(w, stiffness):
    """A stroke width [m] as a force width [N] for a contact law ``c (x - x_lim) + k v``."""
    return None if w is None else w * stiffness


def gap_stroke(x, valve: Valve, sm: Smoothing):
    """The stroke that sets the air gap: min(x, x_lim2) [m].

    (2.33) defines the gap resistance R_c2 = (x_gap - x)/(mu0 A_arm) with x_gap = x_lim2 - x_lim1:
    at the open stop the gap is closed, and a penetration x > x_lim2 of the penalty contact
    (Table 2.4) is a deformation of the contact, not a negative gap. (Evaluating (2.35) beyond the
    stop would let F_mg grow as 1/R_sum^2 without bound: with MODEL.md's x_lim2 there is no
    open-stop equilibrium at U_sup = 32 V, the top of IC2, and the armature runs into R_sum = 0.)
    """
    return smin(x, valve.x_lim2, sm.w("x_v"))


def magnetic_resistance(x, valve: Valve, mu0, sm: Smoothing):
    """R_sum(x) = R_mag - min(x, x_lim2) / (mu0 A_arm) [A/(V s)] (2.33)-(2.35)."""
    return valve.R_mag - gap_stroke(x, valve, sm) / (mu0 * valve.A_arm)


def current_rate(i, v, x, u_term, valve: Valve, mu0, sm: Smoothing):
    """di/dt [A/s] from (2.22) with L = N^2 / R_sum (2.40)-(2.42), dR_sum/dx = -1/(mu0 A_arm) (2.36).

    di/dt = R_sum (u_term - R i) / N^2 - v i / (mu0 A_arm R_sum) (the printed (2.51) is garbled;
    this is its derivation from (2.22), MODEL.md 3). The motional term carries d(gap stroke)/dx,
    which is 0 while the armature presses into its open stop (the inductance no longer changes).
    """
    R_sum = magnetic_resistance(x, valve, mu0, sm)
    opening = 1.0 - step(x - valve.x_lim2, sm.w("x_v"))  # d min(x, x_lim2) / dx
    return R_sum * (u_term - valve.R * i) / valve.N**2 - opening * v * i / (mu0 * valve.A_arm * R_sum)


def magnetic_force(i, x, valve: Valve, mu0, sm: Smoothing):
    """F_mg = (N i)^2 / (2 R_sum^2 mu0 A_arm) [N] (2.37), with the gap closed at the open stop."""
    R_sum = magnetic_resistance(x, valve, mu0, sm)
    return (valve.N * i) ** 2 / (2.0 * R_sum**2 * mu0 * valve.A_arm)


def return_spring_force(x, v, valve: Valve):
    """F_rsp = s (x + x0) + k_v v [N] (2.38)."""
    return valve.s * (x + valve.x0) + valve.k_v * v


def closed(x, valve: Valve, sm: Smoothing):
    """1 while the armature is in the seat, x < x_lim1 (HM7-10,1), else 0."""
    return 1.0 - step(x - valve.x_lim1, sm.w("x_v"))


def flow_area(x, valve: Valve, sm: Smoothing):
    """Flow cross-section A(x) [m^2], Table 2.4.

    0 below the seat (HM1), pi d (x - x_lim1) on the cylindrical opening (HM2), pi d^2/4 once
    x >= d/4 (HM3, HM4): A = pi d clip(x - x_lim1, 0, d/4). The lower band lies above the seat,
    so a valve in its seat has exactly zero area (no leak).
    """
    return math.pi * valve.d * clip(x - valve.x_lim1, 0.0, valve.d / 4.0, sm.w("x_v"), lo_edge="above")


def pressure_force(x, p_in, p_out, valve: Valve, sm: Smoothing):
    """F_dp = (pi d^2/4)(p_in - p_out) [N] while closed, else 0 (2.39), Table 2.4."""
    return closed(x, valve, sm) * valve.A_port * (p_in - p_out)


def limit_force(x, v, valve: Valve, sm: Smoothing):
    """F_lim [N]: seat and open-stop contacts (Table 2.4 with the contact damping k_cv).

    Seat (x < x_lim1): min(0, c_v (x - x_lim1) + k_cv v); stop (x >= x_lim2):
    max(0, c_v (x - x_lim2) + k_cv v); the min/max keeps a contact from pulling (MODEL.md 3).
    """
    w = sm.w("x_v")
    wf = _force_width(w, valve.c_v)
    seat = -closed(x, valve, sm) * ramp(-(valve.c_v * (x - valve.x_lim1) + valve.k_cv * v), wf)
    stop = step(x - valve.x_lim2, w) * ramp(valve.c_v * (x - valve.x_lim2) + valve.k_cv * v, wf)
    return seat + stop


def valve_rates(i, v, x, md, U_sup, p_in, p_out, u_term, valve: Valve, mu0, sm: Smoothing):
    """Time derivatives (di/dt, dv/dt, dx/dt) of one valve, (2.22), (2.13)-(2.15).

    Args: coil current i [A], armature velocity v [m/s] and stroke x [m]; terminal voltage
    u_term [V] from `power_stage.terminal_voltage`; port pressures p_in, p_out [Pa] (load
    valve: p_sup -> p_ch; exhaust valve: p_ch -> p_amb).
    """
    di = current_rate(i, v, x, u_term, valve, mu0, sm)  # (2.22)
    force = (
        magnetic_force(i, x, valve, mu0, sm)  # (2.37)
        - return_spring_force(x, v, valve)  # (2.38)
        - pressure_force(x, p_in, p_out, valve, sm)  # (2.39)
        - limit_force(x, v, valve, sm)  # Table 2.4
    )
    dv = force / valve.m  # (2.14)
    dx = v  # (2.15)
    return jnp.stack([di, dv, dx])

"""The peers: M0, M1 and M2 written once more, outside epcjax, for scipy and CasADi/SUNDIALS.

Nothing here imports epcjax: the equations are restated from MODEL.md (sections 2-6) with the
same smooth switches (cubic smoothstep bands, MODEL.md 3 "Smoothing"; the default widths of
``epcjax.smoothing``) and the same readings of the spec (docs/model-notes.md: the air gap closes
at the open stop; one-sided bands for the flow area and for Pi <= 1), so the peers solve the same smoothed ODE and `bench/work_precision.py`
can check that they agree with epcjax's trajectories.

One model function per plant, written against a tiny `Ops` vocabulary so that the *same* code
builds CasADi SX expressions (CVODES/IDAS, with forward sensitivities through CasADi) and runs on
Python floats (the right-hand side scipy's ``solve_ivp`` calls; its Jacobian comes from CasADi,
"analytic Jacobians where they help").

* `CasadiPeer(model, plugin="cvodes"|"idas", rtol, atol)`: one CasADi integrator per
  constant-input segment of the scenario, states scaled by `SCALE` (so one scalar ``abstol``
  means the same per-state tolerance as epcjax's scaled ``atol``), dense LU (``lapacklu``).
  ``solve(y0)`` -> trajectory on the output grid; ``final_sensitivities(y0)`` -> d y(t1) / d
  lambda for the `SENS_PARAMS` by CVODES forward sensitivities; ``trajectory_sensitivities``
  -> S(t) on the grid.
* `CvodesEnvLoop(rtol, atol)`: the M0 env's plant interval on CVODES (``step(y, duty)``, 5 ms PWM
  with the IC1 projection), the loop `bench/env_peers.py` runs the env against.
* `ScipyPeer(model, method, rtol, atol, jac=True)`: ``scipy.integrate.solve_ivp`` segment by
  segment (Radau, BDF, LSODA), Python right-hand side, CasADi Jacobian.

Usage: ``python bench/peers.py`` solves the clutching scenario with every peer and prints the
step counts, wall times and the difference between CVODES and the Python right-hand side.
"""

from __future__ import annotations

import bisect
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import PchipInterpolator

# ----------------------------------------------------------------------------------------------
# Parameters (MODEL.md 2) and smoothing widths (MODEL.md 3; epcjax.smoothing defaults)
# ----------------------------------------------------------------------------------------------

NOMINAL = dict(
    kappa=1.4, mu0=4e-7 * math.pi, R=287.14, r_DS=0.071, U_BR=71.0,
    alpha=0.6, R_mag=1.2e7, c_v=1e7, k_v=30.0, k_cv=400.0, x_lim1=0.0,
    c_hsp=1e4, x_hsp0=0.06, A_pst=0.0227, V_d=5.5982e-4, m_pst=9.3922, k_ht=8.25, A_ht=0.0689,
    mu_pst=0.1391, k_pst=2251.3825, c_pst=1e8, k_cpst=3e4, x_lim1_pst=-1.0e-3, x_lim2_pst=25.0e-3,
    u_fr=1e4, U_sup=24.0, p_sup=9.5e5, T_sup=293.0, p_amb=1e5, T_amb=293.0,
)  # fmt: skip
SMALL = dict(d=0.0015, d_arm=0.010, s=489.0, x0=0.0102, m=0.012, N=600.0, R_coil=11.3, x_lim2=0.8e-3)
BIG = dict(d=0.0035, d_arm=0.012, s=567.0, x0=0.0063, m=0.016, N=910.0, R_coil=9.1, x_lim2=1.0e-3)
WIDTHS = dict(md=1e-3, i=1e-3, Pi=1e-3, x_v=1e-6, x_pst=1e-5, v_pst=1e-4)

# The clutch characteristic Fl(x) (MODEL.md 2): PCHIP through the knots, linear outside.
FL_X = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.071, 7.0, 10.0, 11.0, 12.0, 13.5, 15.43, 17.5, 20.0, 22.0]) * 1e-3
FL_F = np.array([600.0, 1900.0, 2950.0, 3750.0, 4300.0, 4650.0, 4849.34, 4856.2507, 4700.0, 4950.0,
                 5400.0, 6200.0, 7256.0, 8350.0, 9350.0, 9950.0])  # fmt: skip
CUBIC_FL2 = (1.757567057e6, -2.321384456e8, 9.813212706e9)  # M1/M2 default Fl2 [N], x in m

# Per-state scales (the same choice as epcjax's models: solver works on y / SCALE).
SCALE = {
    "m0": np.array([1.0, 1.0, 1e-3] * 4 + [1e-3, 1e5, 0.1, 1e-2]),
    "m1": np.array([1e5, 0.1, 1e-2]),
    "m2": np.array([1e5, 0.1, 1e-2]),
}
N_STATES = {"m0": 16, "m1": 3, "m2": 3}

# The six parameters of the sensitivity benchmark (MODEL.md symbols).
SENS_PARAMS = ("A_pst", "V_d", "m_pst", "k_pst", "mu_pst", "alpha")


# ----------------------------------------------------------------------------------------------
# The Ops vocabulary: CasADi SX or Python floats
# ----------------------------------------------------------------------------------------------


class FloatOps:
    """Scalar maths on Python floats."""

    sqrt = staticmethod(math.sqrt)
    tanh = staticmethod(math.tanh)

    @staticmethod
    def where(c, a, b):
        return a if c else b

    @staticmethod
    def fmin(a, b):
        return a if a < b else b

    @staticmethod
    def fmax(a, b):
        return a if a > b else b


class CasadiOps:
    """Scalar maths on CasADi SX."""

    sqrt = staticmethod(ca.sqrt)
    tanh = staticmethod(ca.tanh)
    fmin = staticmethod(ca.fmin)
    fmax = staticmethod(ca.fmax)

    @staticmethod
    def where(c, a, b):
        return ca.if_else(c, a, b)


def _band(o, x, w, edge):
    lo = -0.5 * w if edge == "centre" else 0.0
    return o.fmin(o.fmax((x - lo) / w, 0.0), 1.0)


def step(o, x, w, edge="centre"):
    """Smooth Heaviside: cubic smoothstep 3t^2 - 2t^3 on its band (MODEL.md 3)."""
    t = _band(o, x, w, edge)
    return t * t * (3.0 - 2.0 * t)


def ramp(o, x, w, edge="centre"):
    """Smooth max(0, x), exact outside its band: centred band [-w/2, w/2] (the integral of the
    centred step), or band [0, w] (``edge="above"``: w (2 s^2 - s^3), exactly 0 for x <= 0)."""
    t = _band(o, x, w, edge)
    if edge == "above":
        return o.where(x >= w, x, w * t * t * (2.0 - t))
    return o.where(x >= 0.5 * w, x, w * (t**3 - 0.5 * t**4))


def sclip(o, x, lo, hi, w, lo_edge="centre"):
    """Smooth clip(x, lo, hi) = lo + ramp(x - lo) - ramp(x - hi)."""
    return lo + ramp(o, x - lo, w, lo_edge) - ramp(o, x - hi, w)


def smax(o, a, b, w):
    return b + ramp(o, a - b, w)


def smin(o, a, b, w):
    return a - ramp(o, a - b, w)


def ssign(o, x, w):
    return 2.0 * step(o, x, w) - 1.0


def _pchip_tables():
    pc = PchipInterpolator(FL_X, FL_F)
    return pc.c.copy(), pc(FL_X[[0, -1]]), pc.derivative()(FL_X[[0, -1]])


_PC, _FL_END, _FL_SLOPE = _pchip_tables()


def load_force(o, x):
    """Fl(x) [N]: PCHIP (scipy's, the same interpolant as epcjax's interpax table) with linear
    extrapolation outside 0..22 mm."""
    if o is FloatOps:
        if x < FL_X[0]:
            return _FL_END[0] + _FL_SLOPE[0] * (x - FL_X[0])
        if x > FL_X[-1]:
            return _FL_END[1] + _FL_SLOPE[1] * (x - FL_X[-1])
        j = min(max(bisect.bisect_right(FL_X, x) - 1, 0), len(FL_X) - 2)
        d = x - FL_X[j]
        c = _PC[:, j]
        return ((c[0] * d + c[1]) * d + c[2]) * d + c[3]
    out = _FL_END[1] + _FL_SLOPE[1] * (x - FL_X[-1])
    for j in reversed(range(len(FL_X) - 1)):
        d = x - FL_X[j]
        c = _PC[:, j]
        out = ca.if_else(x < FL_X[j + 1], ((c[0] * d + c[1]) * d + c[2]) * d + c[3], out)
    return ca.if_else(x < FL_X[0], _FL_END[0] + _FL_SLOPE[0] * (x - FL_X[0]), out)


def _psi(o, Pi, kappa):
    # Pi clipped to [Pi_crit, 1]: the band of the upper clip lies below 1, so the flow is exactly
    # zero at equal pressures (docs/model-notes.md 6)
    pi_c = (2.0 / (kappa + 1.0)) ** (kappa / (kappa - 1.0))
    w = WIDTHS["Pi"]
    P = smax(o, 1.0 - ramp(o, 1.0 - Pi, w, "above"), pi_c, w)
    y = 2.0 * kappa / (kappa - 1.0) * (P ** (2.0 / kappa) - P ** ((kappa + 1.0) / kappa))
    return o.where(y > 0.0, o.sqrt(o.fmax(y, 1e-300)), 0.0)


def _orifice(o, A_eff, p_up, rho_up, p_down, kappa):
    return A_eff * o.sqrt(p_up * rho_up) * _psi(o, p_down / p_up, kappa)


def _valve_params(P, size):
    base = SMALL if size == "s" else BIG
    v = dict(base)
    for k in ("alpha", "R_mag", "c_v", "k_v", "k_cv", "x_lim1"):
        v[k] = P[k]
    return v


# ----------------------------------------------------------------------------------------------
# The three plants (MODEL.md 3-5)
# ----------------------------------------------------------------------------------------------


def m0_rhs(o, y, md, P):
    """dy/dt of M0 (16 states, SI) for duties md = [sl, bl, se, be] and parameters P."""
    W = WIDTHS
    kappa, R = P["kappa"], P["R"]
    m_ch, p_ch, v_pst, x_pst = y[12], y[13], y[14], y[15]
    V = P["V_d"] + P["A_pst"] * x_pst
    rho_sup = P["p_sup"] / (R * P["T_sup"])
    out, sig = [], []
    for k, size in enumerate(("s", "b", "s", "b")):
        vp = _valve_params(P, size)
        i, v, x = y[3 * k], y[3 * k + 1], y[3 * k + 2]
        A_arm = math.pi * vp["d_arm"] ** 2 / 4.0
        A_port = math.pi * vp["d"] ** 2 / 4.0
        load = k < 2
        p_in, p_out = (P["p_sup"], p_ch) if load else (p_ch, P["p_amb"])
        rho_in = rho_sup if load else m_ch / V
        # power stage (2.44), Table 2.2
        on = step(o, md[k], W["md"], "above")
        cond = step(o, i, W["i"], "above")
        u_term = on * (md[k] * P["U_sup"] - P["r_DS"] * i) + (1.0 - on) * cond * (P["U_sup"] - P["U_BR"])
        # the air gap closes at the open stop: R_sum at min(x, x_lim2) (docs/model-notes.md 1)
        R_sum = vp["R_mag"] - smin(o, x, vp["x_lim2"], W["x_v"]) / (P["mu0"] * A_arm)
        opening = 1.0 - step(o, x - vp["x_lim2"], W["x_v"])
        di = R_sum * (u_term - vp["R_coil"] * i) / vp["N"] ** 2 - opening * v * i / (P["mu0"] * A_arm * R_sum)
        F_mg = (vp["N"] * i) ** 2 / (2.0 * R_sum**2 * P["mu0"] * A_arm)
        F_rsp = vp["s"] * (x + vp["x0"]) + vp["k_v"] * v
        closed = 1.0 - step(o, x - vp["x_lim1"], W["x_v"])
        F_dp = closed * A_port * (p_in - p_out)
        wf = W["x_v"] * vp["c_v"]
        seat = -closed * ramp(o, -(vp["c_v"] * (x - vp["x_lim1"]) + vp["k_cv"] * v), wf)
        stop = step(o, x - vp["x_lim2"], W["x_v"]) * ramp(o, vp["c_v"] * (x - vp["x_lim2"]) + vp["k_cv"] * v, wf)
        dv = (F_mg - F_rsp - F_dp - (seat + stop)) / vp["m"]
        out += [di, dv, v]
        area = math.pi * vp["d"] * sclip(o, x - vp["x_lim1"], 0.0, vp["d"] / 4.0, W["x_v"], lo_edge="above")
        sig.append(_orifice(o, vp["alpha"] * area, p_in, rho_in, p_out, kappa))
    s_in, s_out = sig[0] + sig[1], sig[2] + sig[3]
    T_ch = p_ch * V / (m_ch * R)
    dm = s_in - s_out
    dp = (kappa * R * P["T_sup"] * s_in / V - kappa * p_ch * s_out / m_ch
          - (kappa - 1.0) * P["k_ht"] * P["A_ht"] * (T_ch - P["T_amb"]) / V
          - kappa * p_ch * v_pst * P["A_pst"] / V)  # fmt: skip
    fl2 = load_force(o, x_pst) - P["c_hsp"] * (P["x_hsp0"] - x_pst)
    w, wf = W["x_pst"], W["x_pst"] * P["c_pst"]
    lo = (1.0 - step(o, x_pst - P["x_lim1_pst"], w)) * -ramp(
        o, -(P["c_pst"] * (x_pst - P["x_lim1_pst"]) + P["k_cpst"] * v_pst), wf)
    hi = step(o, x_pst - P["x_lim2_pst"], w) * ramp(
        o, P["c_pst"] * (x_pst - P["x_lim2_pst"]) + P["k_cpst"] * v_pst, wf)
    applied = (p_ch - P["p_amb"]) * P["A_pst"] - fl2 - P["k_pst"] * v_pst - (lo + hi)
    friction = P["mu_pst"] * (p_ch - P["p_amb"]) * P["A_pst"] * ssign(o, v_pst, W["v_pst"])
    return out + [dm, dp, (applied - friction) / P["m_pst"], v_pst]


def _ideal_flows(o, md, p, P):
    """(sigma_in, sigma_out) of the ideal valves (3.12)-(3.13), isothermal supply at T_amb."""
    kappa, R = P["kappa"], P["R"]
    A_s = P["alpha"] * math.pi * SMALL["d"] ** 2 / 4.0
    A_b = P["alpha"] * math.pi * BIG["d"] ** 2 / 4.0
    xi_l = _orifice(o, 1.0, P["p_sup"], P["p_sup"] / (R * P["T_amb"]), p, kappa)
    xi_e = _orifice(o, 1.0, p, p / (R * P["T_amb"]), P["p_amb"], kappa)
    return (md[0] * A_s + md[1] * A_b) * xi_l, (md[2] * A_s + md[3] * A_b) * xi_e


def _fl2_cubic(x):
    c1, c2, c3 = CUBIC_FL2
    return c1 * x + c2 * x**2 + c3 * x**3


def m1_rhs(o, y, md, P):
    """dy/dt of M1 (3.9)-(3.11): [p_ch, v_pst, x_pst]."""
    p, v, x = y
    V = P["V_d"] + P["A_pst"] * x
    s_in, s_out = _ideal_flows(o, md, p, P)
    dp = P["R"] * P["T_amb"] * (s_in - s_out) / V - p * v * P["A_pst"] / V
    friction = P["mu_pst"] * (p - P["p_amb"]) * P["A_pst"] * o.tanh(0.5 * P["u_fr"] * v)
    applied = (p - P["p_amb"]) * P["A_pst"] - _fl2_cubic(x) - P["k_pst"] * v
    return [dp, (applied - friction) / P["m_pst"], v]


def m2_rhs(o, y, md, P):
    """dy/dt of M2 (3.18) with sigma_v the ideal-valve flow (3.17) of the duty schedule."""
    p, v, x = y
    V = P["V_d"] + P["A_pst"] * x
    s_in, s_out = _ideal_flows(o, md, p, P)
    dp = -p * v * P["A_pst"] / V + P["R"] * P["T_amb"] * (s_in - s_out) / V
    dv = ((p - P["p_amb"]) * P["A_pst"] - P["k_pst"] * v - _fl2_cubic(x)) / P["m_pst"]
    return [dp, dv, v]


RHS = {"m0": m0_rhs, "m1": m1_rhs, "m2": m2_rhs}

# ----------------------------------------------------------------------------------------------
# The clutching scenario (MODEL.md 6), restated
# ----------------------------------------------------------------------------------------------

T1 = 1.4
N_SAVE = 1401
Y0 = {
    "m0": np.array([0.0] * 12 + [6.82e-4, 1e5, 0.0, 0.0]),
    "m1": np.array([1e5, 0.0, 0.0]),
    "m2": np.array([1e5, 0.0, 0.0]),
}
Y0_FILLED = {  # (2.75): the engage-* runs
    "m0": np.array([0.0] * 12 + [43.93e-4, 4e5, 0.0, 15.43e-3]),
    "m1": np.array([4e5, 0.0, 15.43e-3]),
}


def _pulses(scenario: str) -> dict[str, list[tuple[float, float]]]:
    """The valves' on-intervals [s] of a duty scenario of MODEL.md 6."""
    if scenario == "clutching":
        return {
            "sl": [(0.05, 0.24)], "bl": [(0.05, 0.24)],
            "se": [(0.40, 0.58), (1.00, 10.0)],
            "be": [(0.40, 0.58)] + [(0.62 + 0.05 * k, 0.62 + 0.05 * k + 0.01) for k in range(7)] + [(1.00, 10.0)],
        }  # fmt: skip
    kind, size = scenario.split("-")
    load = kind == "disengage"
    names = {"small": ("s",), "big": ("b",), "both": ("s", "b")}[size]
    on = (0.05, 0.25) if load else (0.05, 0.85)
    return {v: ([on] if v[0] in names and (v[1] == "l") == load else []) for v in ("sl", "bl", "se", "be")}


def segments(scenario: str = "clutching", t1: float = T1):
    """[(t_a, t_b, md)]: constant duties between switching instants on [0, t1]."""
    pulses = _pulses(scenario)
    edges = sorted({0.0, t1} | {round(t, 12) for ivs in pulses.values() for iv in ivs for t in iv if t < t1})
    segs = []
    for a, b in zip(edges[:-1], edges[1:]):
        mid = 0.5 * (a + b)
        md = [1.0 if any(lo <= mid < hi for lo, hi in pulses[v]) else 0.0 for v in ("sl", "bl", "se", "be")]
        segs.append((a, b, md))
    return segs


def clutching_segments():
    """[(t_a, t_b, md)]: constant duties between switching instants, 0..1.4 s."""
    return segments("clutching", T1)


def initial_state(model: str, scenario: str = "clutching") -> np.ndarray:
    """(2.73) for the clutching and disengage runs, (2.75) for the engage runs."""
    return (Y0_FILLED if scenario.startswith("engage") else Y0)[model].copy()


def output_grid():
    return np.linspace(0.0, T1, N_SAVE)


# ----------------------------------------------------------------------------------------------
# CasADi CVODES / IDAS
# ----------------------------------------------------------------------------------------------


@dataclass
class PeerResult:
    t: np.ndarray
    y: np.ndarray  # (n_t, n_states), SI
    wall: float
    nsteps: int
    extra: dict


def _casadi_ode(model: str, sens: tuple[str, ...] = ()):
    """(z, p, rhs): scaled states z, parameters p = [md (4), sens params], dz/dt."""
    n = N_STATES[model]
    sc = SCALE[model]
    z = ca.SX.sym("z", n)
    p = ca.SX.sym("p", 4 + len(sens))
    P = dict(NOMINAL)
    for k, name in enumerate(sens):
        P[name] = p[4 + k]
    y = [z[k] * sc[k] for k in range(n)]
    md = [p[k] for k in range(4)]
    f = RHS[model](CasadiOps, y, md, P)
    return z, p, ca.vertcat(*[f[k] / sc[k] for k in range(n)])


class CasadiPeer:
    """The clutching scenario on CasADi's SUNDIALS integrators (one per constant-input segment)."""

    def __init__(self, model: str, plugin: str = "cvodes", rtol: float = 1e-6, atol: float = 1e-6,
                 sens: tuple[str, ...] = (), max_num_steps: int = 10_000_000, scenario: str = "clutching",
                 t1: float = T1, n_save: int = N_SAVE):  # fmt: skip
        self.model, self.plugin, self.sens, self.scenario = model, plugin, tuple(sens), scenario
        self.sc = SCALE[model]
        z, p, rhs = _casadi_ode(model, self.sens)
        grid = np.linspace(0.0, t1, n_save)
        opts = dict(abstol=atol, reltol=rtol, max_num_steps=max_num_steps, linear_solver="lapacklu",
                    disable_internal_warnings=True)  # fmt: skip
        if plugin == "idas":
            dae = {"x": z, "p": p, "ode": rhs}
        else:
            dae = {"x": z, "p": p, "ode": rhs}
        self.segments = []
        for a, b, md in segments(scenario, t1):
            inside = grid[(grid > a + 1e-12) & (grid < b - 1e-12)]
            tg = list(inside) + [b]
            F = ca.integrator(f"F_{len(self.segments)}", plugin, dae, a, tg, opts)
            idx = np.searchsorted(grid, np.asarray(tg) - 1e-12)
            self.segments.append((a, b, np.asarray(md), F, idx))
        self.grid = grid
        self.y0 = initial_state(model, scenario)
        self.nominal = np.array([NOMINAL[s] for s in self.sens])

    def _pvec(self, md, lam):
        return np.concatenate([md, lam])

    def solve(self, y0=None, lam=None) -> PeerResult:
        y0 = self.y0 if y0 is None else np.asarray(y0, float)
        lam = self.nominal if lam is None else np.asarray(lam, float)
        t0 = time.perf_counter()
        zk = y0 / self.sc
        Z = np.empty((len(self.grid), len(zk)))
        Z[0] = zk
        nsteps = 0
        for a, b, md, F, idx in self.segments:
            r = F(x0=zk, p=self._pvec(md, lam))
            xf = np.asarray(r["xf"])
            Z[idx] = xf.T
            zk = xf[:, -1]
            nsteps += int(F.stats()["nsteps"])
        wall = time.perf_counter() - t0
        return PeerResult(self.grid, Z * self.sc, wall, nsteps, {})

    def sensitivity_function(self, what: str = "final"):
        """A CasADi Function lam -> d y(t1)/d lam (``what="final"``) or d y(t)/d lam on the grid
        (``"trajectory"``), forward mode (CVODES forward sensitivities)."""
        if not self.sens:
            raise ValueError("construct with sens=SENS_PARAMS")
        lam = ca.MX.sym("lam", len(self.sens))
        zk = ca.DM(self.y0 / self.sc)
        cols = [zk]
        for a, b, md, F, idx in self.segments:
            r = F(x0=zk, p=ca.vertcat(ca.DM(md), lam))
            cols.append(r["xf"])
            zk = r["xf"][:, -1]
        out = zk if what == "final" else ca.horzcat(*cols)
        J = ca.jacobian(ca.vec(out), lam)
        return ca.Function("S", [lam], [J], {"ad_weight": 0, "ad_weight_sp": 0})

    def final_sensitivities(self, fn=None):
        fn = self.sensitivity_function("final") if fn is None else fn
        t0 = time.perf_counter()
        J = np.asarray(fn(self.nominal))
        return J * self.sc[:, None], time.perf_counter() - t0


# ----------------------------------------------------------------------------------------------
# The env loop on CVODES: M0 under 5 ms PWM intervals
# ----------------------------------------------------------------------------------------------

TS = 5e-3  # the env's control interval [s]
RESOLUTION = 1e-6  # the PWM on-time resolution (Section 5.4.2) [s]


def project_ic1(duty) -> np.ndarray:
    """Duties [sl, bl, se, be] in [0, 1] with IC1 by projection, as the env's ``duty`` action
    does: if a load and an exhaust duty are both > 0, the direction with the larger commanded
    flow area (alpha pi d^2 / 4 per valve; load on a tie) is kept and the other set to 0."""
    a = np.clip(np.asarray(duty, float), 0.0, 1.0)
    A_s, A_b = (NOMINAL["alpha"] * math.pi * v["d"] ** 2 / 4.0 for v in (SMALL, BIG))
    if np.any(a[:2] > 0) and np.any(a[2:] > 0):
        keep_load = a[0] * A_s + a[1] * A_b >= a[2] * A_s + a[3] * A_b
        a = a * (np.array([1.0, 1, 0, 0]) if keep_load else np.array([0.0, 0, 1, 1]))
    return a


class CvodesEnvLoop:
    """The M0 env's plant interval as a user would write it on CasADi's CVODES: one integrator
    over the unit interval with the segment length as a parameter (dz/dtau = T f(z, md)), called
    once per constant-duty segment of a 5 ms PWM interval and so re-initialised at every
    switch-off instant (about 3 calls per interval). States scaled by `SCALE` (``abstol`` in
    state-scale units, as the env's atol); dense LU. The plant only: no observation, reward or
    valve-mass meters (the env computes those too).

    ``step(y, duty) -> y'``: the 16 states [SI] after one interval of the duties (projected with
    `project_ic1`; on-times rounded to `RESOLUTION`)."""

    def __init__(self, rtol: float = 1e-4, atol: float = 1e-4, max_num_steps: int = 100_000):
        z, p, rhs = _casadi_ode("m0")
        T = ca.SX.sym("T")
        dae = {"x": z, "p": ca.vertcat(p, T), "ode": T * rhs}
        opts = dict(abstol=atol, reltol=rtol, max_num_steps=max_num_steps, linear_solver="lapacklu",
                    disable_internal_warnings=True)  # fmt: skip
        self.F = ca.integrator("env_interval", "cvodes", dae, 0.0, 1.0, opts)
        self.sc = SCALE["m0"]
        self.calls = 0

    @staticmethod
    def segments(duty) -> list[tuple[float, np.ndarray]]:
        """[(length [s], md (4,))]: the constant-duty segments of one interval."""
        t_off = np.round(project_ic1(duty) * TS / RESOLUTION) * RESOLUTION
        cuts = sorted({0.0, TS} | {float(t) for t in t_off if 0.0 < t < TS})
        return [(b - a, (t_off > a).astype(float)) for a, b in zip(cuts[:-1], cuts[1:])]

    def step(self, y, duty) -> np.ndarray:
        z = np.asarray(y, float) / self.sc
        for length, md in self.segments(duty):
            z = np.asarray(self.F(x0=z, p=np.concatenate([md, [length]]))["xf"]).reshape(-1)
            self.calls += 1
        return z * self.sc


# ----------------------------------------------------------------------------------------------
# scipy solve_ivp
# ----------------------------------------------------------------------------------------------


class ScipyPeer:
    """``solve_ivp`` over the segments: Python right-hand side, CasADi Jacobian (optional)."""

    def __init__(self, model: str, method: str = "LSODA", rtol: float = 1e-6, atol: float = 1e-6, jac: bool = True):
        self.model, self.method, self.rtol, self.atol = model, method, rtol, atol
        self.sc = SCALE[model]
        self.P = dict(NOMINAL)
        z, p, rhs = _casadi_ode(model)
        self._jac = ca.Function("J", [z, p], [ca.jacobian(rhs, z)]) if jac else None
        self.grid = output_grid()

    def _rhs(self, md):
        sc, P, f = self.sc, self.P, RHS[self.model]
        n = len(sc)

        def rhs(t, z):
            y = [z[k] * sc[k] for k in range(n)]
            d = f(FloatOps, y, md, P)
            return np.array([d[k] / sc[k] for k in range(n)])

        return rhs

    def _jac_fn(self, md):
        if self._jac is None:
            return None
        pm = np.asarray(md, float)
        J = self._jac
        return lambda t, z: np.asarray(J(z, pm))

    def solve(self, y0=None) -> PeerResult:
        y0 = Y0[self.model] if y0 is None else np.asarray(y0, float)
        grid = self.grid
        t0 = time.perf_counter()
        zk = y0 / self.sc
        Z = np.empty((len(grid), len(zk)))
        Z[0] = zk
        nfev = njev = nlu = 0
        for a, b, md in clutching_segments():
            inside = grid[(grid > a + 1e-12) & (grid < b - 1e-12)]
            t_eval = np.concatenate([inside, [b]])
            kw = {} if self._jac is None or self.method == "RK45" else {"jac": self._jac_fn(md)}
            r = solve_ivp(self._rhs(md), (a, b), zk, method=self.method, t_eval=t_eval, rtol=self.rtol,
                          atol=self.atol, **kw)  # fmt: skip
            if not r.success:
                raise RuntimeError(f"{self.method} failed on [{a}, {b}]: {r.message}")
            idx = np.searchsorted(grid, t_eval - 1e-12)
            Z[idx] = r.y.T
            zk = r.y[:, -1]
            nfev += r.nfev
            njev += r.njev
            nlu += r.nlu
        wall = time.perf_counter() - t0
        return PeerResult(grid, Z * self.sc, wall, -1, dict(nfev=nfev, njev=njev, nlu=nlu))


def error(y, y_ref, model: str) -> float:
    """The benchmark's error: the largest over states of the RMS (over the output grid) of the
    difference in units of the state scale (`SCALE`, the scaling of the tolerances)."""
    d = (np.asarray(y) - np.asarray(y_ref)) / SCALE[model]
    return float(np.max(np.sqrt(np.mean(d**2, axis=0))))


def l2_percent(t, y, y_ref):
    """The thesis' L2 index (3.3) in % of each column (trapezoidal)."""
    T = t[-1] - t[0]
    mean = np.trapezoid(y_ref, t, axis=0) / T
    return 100.0 * np.sqrt(np.trapezoid(((y_ref - y) / mean) ** 2, t, axis=0) / T)


if __name__ == "__main__":
    for model in ("m2", "m1", "m0"):
        ref = CasadiPeer(model, rtol=1e-10, atol=1e-10).solve()
        for plugin in ("cvodes", "idas"):
            r = CasadiPeer(model, plugin).solve()
            print(f"{model} {plugin}: {r.wall:.3f} s, {r.nsteps} steps, err {error(r.y, ref.y, model):.2e}")
        for method in ("LSODA", "BDF", "Radau"):
            r = ScipyPeer(model, method).solve()
            print(f"{model} scipy {method}: {r.wall:.3f} s, {r.extra}, err {error(r.y, ref.y, model):.2e}")

"""M0: the detailed hybrid model of Chapter 2, 16 states (2.46), 4 duties, 5 disturbances."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..characteristic import load_force_fl2
from ..params import Params, Valve, default_params
from ..physics import chamber, piston, power_stage, valve
from ..physics.flow import orifice_flow
from ..smoothing import DEFAULT, Smoothing
from ..switches import sign
from .base import HybridPlant, Sparsity, ValveChamberPlant

VALVES = ("sl", "bl", "se", "be")
STATE_NAMES = tuple(f"{q}_{j}" for j in VALVES for q in ("i", "v", "x")) + ("m_ch", "p_ch", "v_pst", "x_pst")
OUTPUT_NAMES = ("i_sl", "i_bl", "i_se", "i_be", "p_ch", "x_pst", "U_sup", "p_sup")  # (2.49)


def _four_valves(params: Params) -> Valve:
    """The small/big parameter sets arranged as [sl, bl, se, be] (leaves of shape (..., 4))."""
    return jax.tree_util.tree_map(
        lambda s, b: jnp.stack([s, b, s, b], axis=-1), params.small, params.big
    )


FREE, SLIP, STICK = 0, 1, 2  # friction modes, see `HybridMode`
V_TOL = 1e-9  # m/s: a slip phase ends once the velocity has reversed by this much
F_TOL = 1e-6  # N: a stick phase ends once |F_applied| exceeds F_c by this much
CURRENTS = np.array([0, 3, 6, 9])  # indices of i_sl, i_bl, i_se, i_be in (2.46)
V_PST = 14  # index of v_pst in (2.46)


class HybridMode(eqx.Module):
    """Discrete state of the hard-mode hybrid automaton (leaves: no recompilation).

    Ordinary solves leave it at its default. The exact hard-mode solve (`M0.start_phase`) sets it
    phase by phase:

    * ``friction`` = `FREE` (0): F_fr = F_c sign(v_pst) with the smoothing's width;
      `SLIP` (1): F_fr = F_c ``direction`` (a slip phase of known sign, Table 2.6 HM12,1/3);
      `STICK` (2): F_fr equals the applied force, so v_pst stays 0 (HM12,2).
    * ``released`` (4,): per valve, the coil current has reached 0 after a switch-off, so the
      power stage holds HM3 (u_term = 0, i = 0) exactly instead of the avalanche HM2.
    """

    friction: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, dtype=jnp.int32), default=FREE)
    direction: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, dtype=float), default=0.0)
    released: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, dtype=bool), default=(False,) * 4)


class M0Algebraic(eqx.Module):
    """M0's algebraic variables at one instant (`M0.algebraic`); arrays of shape (4,) are per
    valve [sl, bl, se, be].

    Attributes:
        valves: the four `Valve` parameter sets stacked (leaves of shape (4,)).
        i, v, x: coil currents [A], armature velocities [m/s], strokes [m].
        m_ch, p_ch, v_pst, x_pst: chamber mass [kg], pressure [Pa], piston velocity [m/s] and
            stroke [m].
        V: chamber volume [m^3] (2.23).
        u_term: terminal voltages [V] (2.43).
        p_in, p_out: upstream and downstream port pressures [Pa].
        sigma: valve mass flows [kg/s] (2.67)-(2.68).
    """

    valves: Valve
    i: Float[Array, "4"]
    v: Float[Array, "4"]
    x: Float[Array, "4"]
    m_ch: Float[Array, ""]
    p_ch: Float[Array, ""]
    v_pst: Float[Array, ""]
    x_pst: Float[Array, ""]
    V: Float[Array, ""]
    u_term: Float[Array, "4"]
    p_in: Float[Array, "4"]
    p_out: Float[Array, "4"]
    sigma: Float[Array, "4"]


def _m0_sparsity() -> Sparsity:
    n = 16
    P = np.zeros((n, n), dtype=bool)
    M, PCH, V, X = 12, 13, 14, 15
    for k in range(4):
        i, v, x = 3 * k, 3 * k + 1, 3 * k + 2
        P[i, [i, v, x]] = True
        P[v, [i, v, x, PCH]] = True
        P[x, v] = True
        P[[M, PCH], x] = True
    P[M, [M, PCH, X]] = True
    P[PCH, [M, PCH, V, X]] = True
    P[V, [PCH, V, X]] = True
    P[X, V] = True
    color = np.zeros(n, dtype=int)
    for k in range(4):
        color[3 * k] = 0
        color[3 * k + 1] = 1
        color[3 * k + 2] = 2 + k
    color[X], color[M], color[PCH], color[V] = 0, 1, 6, 7
    return Sparsity(P, color, border=(M, PCH, V, X))  # the valves are the arrow's blocks


_M0_SPARSITY = _m0_sparsity()


class M0(ValveChamberPlant, HybridPlant):
    """The detailed model: four valves with power stages, chamber mass and energy, piston.

    State (2.46): [i, v, x] for sl, bl, se, be, then m_ch [kg], p_ch [Pa], v_pst [m/s],
    x_pst [m]. Input u = [md_sl, md_bl, md_se, md_be] (2.48). Disturbances from
    ``params.disturbances`` (2.47).
    """

    params: Params = eqx.field(default_factory=lambda: default_params("m0"))
    smoothing: Smoothing = DEFAULT
    mode: HybridMode = eqx.field(default_factory=HybridMode)

    name: ClassVar[str] = "m0"
    state_names: ClassVar[tuple[str, ...]] = STATE_NAMES
    input_kind: ClassVar[str] = "duty"
    state_scale: ClassVar[np.ndarray] = np.array([1.0, 1.0, 1e-3] * 4 + [1e-3, 1e5, 0.1, 1e-2])
    depends_on_time: ClassVar[bool] = False
    n_valves: ClassVar[int] = 4
    # Fixed Rosenbrock steps diverge on M0: the armatures hit the seat and the stroke stop through
    # contact forces smoothed over ~1 um (k_c), so the vector field changes its stiffness by orders
    # of magnitude within a micrometre, and a linearly implicit step whose stage crosses that band
    # has a Jacobian wrong by orders of magnitude (docs/performance.md, "Fixed steps").
    fixed_steps_safe: ClassVar[bool] = False

    def jacobian_sparsity(self) -> Sparsity:
        """The structural pattern of M0's Jacobian (MODEL.md 3), coloured with 8 colours.

        Valve k (states i, v, x at 3k..3k+2) depends on its own states and on p_ch (the pressure
        force of a closed valve); the chamber (m_ch, p_ch) on every valve stroke (flow areas),
        m_ch, p_ch, v_pst, x_pst; the piston on p_ch, v_pst, x_pst. Colours: all currents and
        x_pst; all armature velocities and m_ch; each valve stroke; p_ch; v_pst.
        """
        return _M0_SPARSITY

    def valve_mass_flows(self, t, y, md):
        """The orifice flows of sl, bl, se, be [kg/s] (2.67)-(2.68)."""
        return self.algebraic(y, md).sigma

    def algebraic(self, y, md) -> "M0Algebraic":
        """The algebraic variables at state ``y`` under duties ``md``: what the state equations
        and the outputs are made of (`M0Algebraic`)."""
        p, sm = self.params, self.smoothing
        d, c = p.disturbances, p.constants
        valves = _four_valves(p)
        i, v, x = y[0:12:3], y[1:12:3], y[2:12:3]
        m_ch, p_ch, v_pst, x_pst = y[12], y[13], y[14], y[15]
        V = chamber.volume(x_pst, p.chamber.V_d, p.piston.A_pst)  # (2.23)
        u_term = power_stage.terminal_voltage(md, i, d.U_sup, p.power_stage, sm, self.mode.released)  # (2.43)
        # Port pressures (load valves p_sup -> p_ch, exhaust p_ch -> p_amb); the load valves upstream density.
        p_in = jnp.stack([d.p_sup, d.p_sup, p_ch, p_ch])
        p_out = jnp.stack([p_ch, p_ch, d.p_amb, d.p_amb])
        rho_sup = d.p_sup / (c.R * d.T_sup)
        A = valve.flow_area(x, valves, sm)  # Table 2.4
        # sl and bl share the ratio p_ch / p_sup, se and be p_amb / p_ch: the flow per unit of
        # effective area once per port pair (its pow is most of a chamber right-hand side's cost)
        flux = orifice_flow(1.0, jnp.stack([d.p_sup, p_ch]), jnp.stack([rho_sup, m_ch / V]), jnp.stack([p_ch, d.p_amb]),
                            c.kappa, sm)  # fmt: skip
        sigma = valves.alpha * A * jnp.repeat(flux, 2)  # (2.67)-(2.68)
        return M0Algebraic(valves=valves, i=i, v=v, x=x, m_ch=m_ch, p_ch=p_ch, v_pst=v_pst, x_pst=x_pst,
                           V=V, u_term=u_term, p_in=p_in, p_out=p_out, sigma=sigma)  # fmt: skip

    def vector_field(self, t, y, md):
        """dy/dt of (2.51)-(2.66)."""
        p, sm = self.params, self.smoothing
        d, c = p.disturbances, p.constants
        a = self.algebraic(y, md)
        dvalves = valve.valve_rates(
            a.i, a.v, a.x, md, d.U_sup, a.p_in, a.p_out, a.u_term, a.valves, c.mu0, sm
        )  # (2.51)-(2.62), shape (3, 4)
        return jnp.concatenate([dvalves.T.reshape(-1), self._chamber_rates(a)])

    def _chamber_rates(self, a):
        """d(m_ch, p_ch, v_pst, x_pst)/dt (2.63)-(2.66) from `algebraic`."""
        p = self.params
        d, c = p.disturbances, p.constants
        sigma = a.sigma
        sigma_in, sigma_out = sigma[0] + sigma[1], sigma[2] + sigma[3]
        dm = chamber.mass_rate(sigma_in, sigma_out)  # (2.63)
        dp = chamber.pressure_rate(
            a.p_ch, a.m_ch, a.V, a.v_pst, sigma_in, sigma_out, d.T_sup, d.T_amb,
            c.kappa, c.R, p.chamber.k_ht, p.chamber.A_ht, p.piston.A_pst,
        )  # (2.64)
        applied, F_c = self.piston_forces(a)
        friction = self._friction(applied, F_c, a.v_pst)  # Table 2.6
        dv_pst = piston.acceleration(applied, friction, p.piston)  # (2.65)
        dx_pst = a.v_pst  # (2.66)
        return jnp.stack([dm, dp, dv_pst, dx_pst])

    # --- the blocks of the split scheme (`epcjax.solvers._waveform`) ------------------------------------
    # M0 is four valve blocks coupled to the chamber/piston block only through p_ch (the pressure
    # force on a closed valve, (2.39)) and the strokes x_j (the flow areas, Table 2.4). These two
    # methods give each block's rows of `vector_field` from its own states and the coupling
    # variables alone (tests/models/test_m0_blocks.py checks them against `vector_field`).

    def valve_block_rates(self, k, z, md, p_ch):
        """d(i, v, x)/dt [A/s, m/s^2, m/s] of valve ``k`` alone: rows 3k..3k+2 of `vector_field`.

        Args:
            k: valve index (0..3 for sl, bl, se, be; may be traced, e.g. under vmap).
            z: (i [A], v [m/s], x [m]) of that valve.
            md: its duty input [-].
            p_ch: chamber pressure [Pa] (the load valves' outlet, the exhaust valves' inlet).
        """
        p, sm = self.params, self.smoothing
        d = p.disturbances
        # [sl, bl, se, be]: the small valves' parameters at even k, the big ones' at odd k (a select
        # of each leaf: with k traced, a stack of all four and a take would be a gather per leaf)
        vk = jax.tree_util.tree_map(lambda s, b: jnp.where(k % 2 == 0, s, b), p.small, p.big)
        i, v, x = z[0], z[1], z[2]
        released = jnp.take(jnp.broadcast_to(self.mode.released, (4,)), k)
        u_term = power_stage.terminal_voltage(md, i, d.U_sup, p.power_stage, sm, released)  # (2.43)
        load = k < 2  # load valves p_sup -> p_ch, exhaust valves p_ch -> p_amb
        p_in = jnp.where(load, d.p_sup, p_ch)
        p_out = jnp.where(load, p_ch, d.p_amb)
        return valve.valve_rates(i, v, x, md, d.U_sup, p_in, p_out, u_term, vk, p.constants.mu0, sm)  # (2.51)-(2.62)

    def chamber_block_rates(self, x_v, yc):
        """(d(m_ch, p_ch, v_pst, x_pst)/dt, sigma) of the chamber/piston block: rows 12..15 of
        `vector_field` and the four valve mass flows sigma [kg/s] (2.67)-(2.68).

        Args:
            x_v: (4,) valve strokes [m] of sl, bl, se, be (they set the flow areas, Table 2.4).
            yc: (m_ch [kg], p_ch [Pa], v_pst [m/s], x_pst [m]).
        """
        zeros = jnp.zeros_like(x_v)
        y = jnp.concatenate([jnp.stack([zeros, zeros, x_v], axis=-1).reshape(-1), yc])
        a = self.algebraic(y, zeros)  # the valve currents and velocities do not enter these rows
        return self._chamber_rates(a), a.sigma

    def piston_forces(self, a):
        """(applied force without friction [N], friction level F_c [N]) from `algebraic`."""
        p = self.params
        fl2 = load_force_fl2(p.load, p.piston.c_hsp, p.piston.x_hsp0, a.x_pst)  # Fl - helper spring
        limit = piston.limit_force(a.x_pst, a.v_pst, p.piston, self.smoothing)  # Table 2.5
        applied = piston.applied_force(a.p_ch, p.disturbances.p_amb, a.v_pst, fl2, limit, p.piston)
        return applied, piston.friction_level(a.p_ch, p.disturbances.p_amb, p.piston)

    def _friction(self, applied, F_c, v_pst):
        """F_fr [N] in the current `HybridMode` (HM12,1-3 of Table 2.6)."""
        free = F_c * sign(v_pst, self.smoothing.w("v_pst"))
        mode = self.mode.friction
        return jnp.where(mode == SLIP, F_c * self.mode.direction, jnp.where(mode == STICK, applied, free))

    # --- the hybrid automaton of the hard mode (`epcjax.solvers.solve_hybrid`) ----------------
    # Coulomb friction (Table 2.6): a slip phase (direction s, F_fr = s F_c) ends when s v_pst
    # falls below -V_TOL (the piston stopped; it then sticks if |F_applied| <= F_c, else slips
    # towards F_applied); a stick phase (F_fr = F_applied) ends when |F_applied| exceeds
    # F_c + F_TOL. The power stage (Table 2.2): an avalanching coil (md = 0, i > 0) ends its phase
    # when i crosses 0; i is then set to 0 and the valve marked released (u_term = 0 held exactly
    # until it is switched on). V_TOL and F_TOL only make each condition start strictly positive.

    def needs_phases(self) -> bool:
        from ..validation import is_concrete

        friction = self.mode.friction
        return bool(self.smoothing.hard and is_concrete(friction) and int(np.asarray(friction)) == FREE)

    def _friction_at_rest(self, inputs, t, y):
        # t and y as arrays: filter_jit treats a Python float as static (a recompile per phase)
        applied, F_c = (float(v) for v in _piston_forces_jit(self, inputs, jnp.asarray(t, float), jnp.asarray(y, float)))
        return (STICK, 0.0) if abs(applied) <= F_c else (SLIP, float(np.sign(applied)))

    def start_phase(self, inputs, t, y, first: bool) -> "M0":
        y = np.asarray(y, dtype=float)
        friction, direction = int(np.asarray(self.mode.friction)), float(np.asarray(self.mode.direction))
        if first:
            friction, direction = (SLIP, float(np.sign(y[V_PST]))) if y[V_PST] != 0.0 else self._friction_at_rest(inputs, t, y)
        elif friction == STICK:  # a stick phase that ended (breakaway) is re-decided here
            friction, direction = self._friction_at_rest(inputs, t, y)
        md = np.asarray(inputs(jnp.asarray(t), jnp.asarray(y), self))
        released = (md <= 0.0) & (y[CURRENTS] <= 0.0)  # a switched-off coil without current
        return eqx.tree_at(lambda m: m.mode, self, HybridMode(friction=friction, direction=direction, released=released))

    def phase_condition(self, t, y, inputs):
        applied, F_c = self.piston_forces(self.algebraic(y, inputs(t, y, self)))
        mode = self.mode
        friction = jnp.where(mode.friction == SLIP, (mode.direction * y[V_PST] + V_TOL) / 1e-3,
                             (F_TOL + F_c - jnp.abs(applied)) / 1e3)  # fmt: skip
        md = inputs(t, y, self)
        avalanche = (md <= 0.0) & (~mode.released)
        currents = jnp.where(avalanche, y[CURRENTS], 1.0)  # [A]
        return jnp.minimum(friction, jnp.min(currents))

    def after_event(self, inputs, t, y):
        y = np.array(y, dtype=float)
        mode = self.mode
        md = np.asarray(inputs(jnp.asarray(t), jnp.asarray(y), self))
        avalanche = (md <= 0.0) & ~np.asarray(mode.released)
        y[CURRENTS] = np.where(avalanche & (y[CURRENTS] <= 1e-12), 0.0, y[CURRENTS])
        friction, direction = int(np.asarray(mode.friction)), float(np.asarray(mode.direction))
        if friction == SLIP and direction * y[V_PST] <= 0.0:
            y[V_PST] = 0.0  # the piston stopped
            friction, direction = self._friction_at_rest(inputs, t, y)
        return y, eqx.tree_at(lambda m: m.mode, self, HybridMode(friction=friction, direction=direction,
                                                                  released=mode.released))  # fmt: skip

    def outputs(self, t, y, md):
        """u_term_* [V], sigma_* [kg/s], T_ch [K], V_ch [m^3] and the measured outputs (2.69)."""
        p = self.params
        a = self.algebraic(y, md)
        out = {f"u_term_{j}": a.u_term[k] for k, j in enumerate(VALVES)}
        out.update({f"sigma_{j}": a.sigma[k] for k, j in enumerate(VALVES)})
        out["T_ch"] = chamber.temperature(a.p_ch, a.V, a.m_ch, p.constants.R)  # (2.25)
        out["V_ch"] = a.V
        out["y"] = measured_outputs(y, p)
        return out


def _piston_forces(model: M0, inputs, t, y):
    return model.piston_forces(model.algebraic(y, inputs(t, y, model)))


_piston_forces_jit = eqx.filter_jit(_piston_forces)  # the host-side stick/slip decisions


def measured_outputs(y, params: Params):
    """y = C x + E d (2.69)-(2.71): [i_sl, i_bl, i_se, i_be, p_ch, x_pst, U_sup, p_sup]."""
    d = params.disturbances
    return jnp.stack([y[0], y[3], y[6], y[9], y[13], y[15], d.U_sup, d.p_sup])

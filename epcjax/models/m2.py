"""M2: the control-oriented input-affine model (3.18)-(3.27): dx/dt = f(x) + g(x) sigma_v."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..characteristic import load_force_fl2
from ..params import Params, default_params
from ..physics import chamber, piston
from ..physics.ideal_valves import mass_flow_limits
from ..smoothing import DEFAULT, Smoothing
from .base import PlantModel


class M2(PlantModel):
    """State [p_ch [Pa], v_pst [m/s], x_pst [m]]; input the total valve mass flow sigma_v [kg/s].

    No friction (M2A2), no hybrid term (M2A1). `f` and `g` are exposed for Lie derivatives and
    the controllers; `sigma_limits` gives the pressure-dependent input limits of Section 5.3.2.
    """

    params: Params = eqx.field(default_factory=lambda: default_params("m2"))
    smoothing: Smoothing = DEFAULT

    name: ClassVar[str] = "m2"
    state_names: ClassVar[tuple[str, ...]] = ("p_ch", "v_pst", "x_pst")
    input_kind: ClassVar[str] = "mass_flow"
    state_scale: ClassVar[np.ndarray] = np.array([1e5, 0.1, 1e-2])
    depends_on_time: ClassVar[bool] = False

    def valve_mass_flows(self, t, y, sigma_v):
        """[max(sigma_v, 0), 0, max(-sigma_v, 0), 0] [kg/s]: M2 has one total flow, booked on the
        small valves (no per-valve split)."""
        z = jnp.zeros_like(sigma_v)
        return jnp.stack([jnp.maximum(sigma_v, 0.0), z, jnp.maximum(-sigma_v, 0.0), z])

    def f(self, y):
        """Drift f(x) (3.19)-(3.21)."""
        p = self.params
        p_ch, v_pst, x_pst = y[0], y[1], y[2]
        V = chamber.volume(x_pst, p.chamber.V_d, p.piston.A_pst)
        f1 = chamber.pressure_rate_isothermal(p_ch, V, v_pst, 0.0, p.disturbances.T_amb, p.constants.R, p.piston.A_pst)  # (3.19)
        fl2 = load_force_fl2(p.load, p.piston.c_hsp, p.piston.x_hsp0, x_pst)
        applied = piston.applied_force(p_ch, p.disturbances.p_amb, v_pst, fl2, 0.0, p.piston)
        f2 = piston.acceleration(applied, 0.0, p.piston)  # (3.20): no friction (M2A2)
        return jnp.stack([f1, f2, v_pst])  # (3.21)

    def g(self, y):
        """Input vector field g(x) = [R T_amb / V, 0, 0] (3.22)-(3.24)."""
        p = self.params
        V = chamber.volume(y[2], p.chamber.V_d, p.piston.A_pst)
        g1 = p.constants.R * p.disturbances.T_amb / V  # (3.22)
        return jnp.stack([g1, jnp.zeros_like(g1), jnp.zeros_like(g1)])

    def vector_field(self, t, y, sigma_v):
        """(3.18): f(x) + g(x) sigma_v."""
        return self.f(y) + self.g(y) * sigma_v

    def h(self, y):
        """Performance output z = x_pst (3.27)."""
        return y[2]

    def sigma_limits(self, p_ch):
        """(sigma_min(p), sigma_max(p)) [kg/s], all ideal valves of one direction open."""
        return mass_flow_limits(p_ch, self.params, self.smoothing)

    def outputs(self, t, y, sigma_v):
        lo, hi = self.sigma_limits(y[0])
        return {"sigma_v": jnp.asarray(sigma_v) * jnp.ones_like(y[0]), "sigma_min": lo, "sigma_max": hi,
                "T_ch": self.params.disturbances.T_amb * jnp.ones_like(y[0]),
                "y": jnp.stack([y[0], y[2]])}  # (3.25) fmt: skip

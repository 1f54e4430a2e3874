"""M1: the simplified model for simulation (3.6)-(3.13): ideal valves, isothermal, sigmoid friction."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..characteristic import load_force_fl2
from ..params import Params, default_params
from ..physics import chamber, piston
from ..physics.ideal_valves import ideal_valve_flows, xi_exhaust, xi_load
from ..smoothing import DEFAULT, Smoothing
from .base import PlantModel


class M1(PlantModel):
    """State [p_ch [Pa], v_pst [m/s], x_pst [m]] (3.6); input the four duties (2.48).

    Assumptions M1A1-M1A7: instantaneous valves scaled by their duty, isothermal gas at T_amb,
    no piston stroke limits, friction tanh(u_fr v/2) (3.5), helper spring merged into Fl2.
    """

    params: Params = eqx.field(default_factory=lambda: default_params("m1"))
    smoothing: Smoothing = DEFAULT

    name: ClassVar[str] = "m1"
    state_names: ClassVar[tuple[str, ...]] = ("p_ch", "v_pst", "x_pst")
    input_kind: ClassVar[str] = "duty"
    state_scale: ClassVar[np.ndarray] = np.array([1e5, 0.1, 1e-2])
    depends_on_time: ClassVar[bool] = False

    def valve_mass_flows(self, t, y, md):
        """The ideal-valve flows of sl, bl, se, be [kg/s] (3.12)-(3.13), each valve's share."""
        p, sm = self.params, self.smoothing
        xl, xe = xi_load(y[0], p, sm), xi_exhaust(y[0], p, sm)
        A_s, A_b = p.small.A_eff, p.big.A_eff
        return jnp.stack([md[0] * A_s * xl, md[1] * A_b * xl, md[2] * A_s * xe, md[3] * A_b * xe])

    def vector_field(self, t, y, md):
        """dy/dt of (3.9)-(3.11)."""
        p, sm = self.params, self.smoothing
        d = p.disturbances
        p_ch, v_pst, x_pst = y[0], y[1], y[2]
        V = chamber.volume(x_pst, p.chamber.V_d, p.piston.A_pst)  # (2.23)
        sigma_in, sigma_out = ideal_valve_flows(md, p_ch, p, sm)  # (3.12)-(3.13)
        dp = chamber.pressure_rate_isothermal(p_ch, V, v_pst, sigma_in - sigma_out, d.T_amb, p.constants.R, p.piston.A_pst)  # (3.9)
        fl2 = load_force_fl2(p.load, p.piston.c_hsp, p.piston.x_hsp0, x_pst)
        friction = piston.sigmoid_friction(p_ch, d.p_amb, v_pst, p.piston)  # (3.5)
        applied = piston.applied_force(p_ch, d.p_amb, v_pst, fl2, 0.0, p.piston)  # no limits (M1A3)
        dv = piston.acceleration(applied, friction, p.piston)  # (3.10)
        return jnp.stack([dp, dv, v_pst])  # (3.11)

    def outputs(self, t, y, md):
        p = self.params
        sigma_in, sigma_out = ideal_valve_flows(md, y[0], p, self.smoothing)
        return {"sigma_in": sigma_in, "sigma_out": sigma_out, "sigma_v": sigma_in - sigma_out,
                "T_ch": p.disturbances.T_amb * jnp.ones_like(y[0]),
                "y": jnp.stack([y[0], y[2], p.disturbances.p_sup])}  # (3.8) fmt: skip

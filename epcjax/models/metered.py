"""`Metered`: a plant plus the mass through each of its valves, integrated alongside."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .base import PlantModel, Sparsity

METER_NAMES = ("mass_sl", "mass_bl", "mass_se", "mass_be")  # kg through each valve


class Metered(PlantModel):
    """``inner`` plus four states: the mass through each valve [kg] since t0, the integral of
    `PlantModel.valve_mass_flows` (M0: the orifice flows (2.67)-(2.68); M1: the ideal-valve flows
    (3.12)-(3.13); M2: sigma_v booked on the small valves). The meters do not feed back into the
    plant. ``params``/``smoothing``, the name and the input are the inner model's."""

    inner: PlantModel

    @property
    def params(self):
        return self.inner.params

    @property
    def smoothing(self):
        return self.inner.smoothing

    @property
    def name(self) -> str:
        return self.inner.name

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(self.inner.state_names) + METER_NAMES

    @property
    def input_kind(self) -> str:
        return self.inner.input_kind

    @property
    def state_scale(self) -> np.ndarray:
        return np.concatenate([np.asarray(self.inner.state_scale), np.full(4, 1e-4)])

    @property
    def fixed_steps_safe(self) -> bool:
        return self.inner.fixed_steps_safe

    @property
    def depends_on_time(self) -> bool:
        return self.inner.depends_on_time

    def jacobian_sparsity(self) -> Sparsity:
        """The inner plant's pattern plus the meter rows: a meter's rate is a valve flow and
        depends on the plant states as the chamber's balance row does (`PlantModel.meter_row`);
        the colour count stays the inner plant's."""
        inner = self.inner.jacobian_sparsity()
        inner = Sparsity.dense(self.inner.n_states) if inner is None else inner
        return inner.with_rows_like(self.inner.meter_row(), len(METER_NAMES))

    def meter_rates(self, t, y, u) -> Float[Array, "4"]:
        """Mass flow through each valve [kg/s] at plant state ``y`` under input ``u``."""
        return self.inner.valve_mass_flows(t, y, u)

    def vector_field(self, t, y, u):
        yp = y[: self.inner.n_states]
        return jnp.concatenate([self.inner.vector_field(t, yp, u), self.meter_rates(t, yp, u)])

    def outputs(self, t, y, u):
        return self.inner.outputs(t, y[: self.inner.n_states], u)

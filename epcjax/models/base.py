"""What every plant model provides (the seam between physics, solving and control)."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

from ..params import Params
from ..smoothing import Smoothing


class PlantModel(eqx.Module):
    """A plant: ``vector_field(t, y, u) -> dy/dt`` plus the metadata the solver and the I/O need.

    Class attributes:
        name: ``"m0"``, ``"m1"`` or ``"m2"``.
        state_names: MODEL.md's state names, in order.
        input_kind: ``"duty"`` (u = [md_sl, md_bl, md_se, md_be] in [0, 1]) or ``"mass_flow"``
            (u = sigma_v [kg/s]).
        state_scale: typical magnitude of each state, used to scale the solver's tolerances.
    """

    params: eqx.AbstractVar[Params]
    smoothing: eqx.AbstractVar[Smoothing]

    name: ClassVar[str]
    state_names: ClassVar[tuple[str, ...]]
    input_kind: ClassVar[str]
    state_scale: ClassVar[np.ndarray]

    def vector_field(self, t, y: Float[Array, " n"], u) -> Float[Array, " n"]:
        raise NotImplementedError

    def outputs(self, t, y, u) -> dict[str, Array]:
        """Named algebraic outputs (measured outputs, flows, temperatures) at one instant."""
        raise NotImplementedError

    @property
    def n_states(self) -> int:
        return len(self.state_names)

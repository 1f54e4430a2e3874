"""Inputs as functions of time (and, for mass-flow inputs, of the state).

Every input is an `equinox.Module` called as ``u = inputs(t, y, model)`` with ``jump_times()``
giving its known switching instants (passed to the solver as jump times, so no step straddles a
switch). Its arrays are leaves: a new schedule of the same shape reuses the compiled solve.

* `DutySchedule` - piecewise-constant PWM duties [md_sl, md_bl, md_se, md_be] (M0, M1; M2 via
  `IdealValveFlow`). Validated: finite, IC3 (0 <= md <= 1), IC1 (no load and exhaust valve
  open together, unless ``allow_ic1=True``).
* `MassFlowSchedule` - piecewise-constant sigma_v [kg/s] for M2.
* `IdealValveFlow` - sigma_v of the ideal valves (3.17) driven by a duty schedule, evaluated on
  the model's own pressure (M2 in the clutching comparison, Fig. 3.4).
* `MaxMassFlow` - sigma_max(p) or sigma_min(p): the maximal-flow runs of Fig. 4.2.

A sampled-data controller drives any model through the same interface: between two samples the
input is a `DutySchedule.constant` (or `MassFlowSchedule.constant`) held by a zero-order hold.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .validation import is_concrete
from .validation import as_float_array as _arr

VALVE_INDEX = {"sl": 0, "bl": 1, "se": 2, "be": 3}
PAD_TIME = 1e9  # padded switching instants lie far beyond any horizon [s]


class Input(eqx.Module):
    """What drives a plant: ``__call__(t, y, model) -> u`` (the duties or sigma_v the model's
    `vector_field` takes), its switching instants ``jump_times()`` (solver steps land on them and
    never straddle one) and, for the solvers' fast loop, its value held over one step.

    Class attribute ``is_constant``: the input does not depend on t (a held input, `MaxMassFlow`).
    """

    is_constant: ClassVar[bool] = False

    @abc.abstractmethod
    def __call__(self, t, y, model):
        """The input u at time ``t`` [s] and plant state ``y``."""

    def jump_times(self) -> Array | None:
        """Switching instants [s] (sorted), or ``None``."""
        return None

    def held(self, t) -> "Input | None":
        """The input on a solver step that starts at ``t`` (steps never straddle a switching
        instant) as an input without a time lookup, or ``None`` if it has no such form."""
        return None


class Held(Input):
    """A constant input: ``value`` is what ``__call__`` returns (a piecewise-constant schedule on
    one solver step, `PiecewiseConstant.held`)."""

    value: Array
    is_constant: ClassVar[bool] = True

    def __call__(self, t, y, model):
        return self.value

    def held(self, t) -> "Held":
        return self


class PiecewiseConstant(Input):
    """``values[k]`` holds on ``[t_switch[k-1], t_switch[k])`` (right-continuous).

    Attributes:
        t_switch: non-decreasing switching instants [s], shape (n,).
        values: shape (n + 1, m), one row per interval.
    """

    t_switch: Float[Array, " n"] = eqx.field(converter=_arr)
    values: Float[Array, "n1 m"] = eqx.field(converter=_arr)

    def __check_init__(self):
        name = type(self).__name__
        if not is_concrete((self.t_switch, self.values)):
            return
        ts, vals = np.asarray(self.t_switch), np.asarray(self.values)
        if ts.ndim != 1 or vals.ndim != 2 or vals.shape[0] != ts.shape[0] + 1:
            raise ValueError(f"{name}: need t_switch (n,) and values (n+1, m), got {ts.shape} and {vals.shape}")
        if not np.all(np.isfinite(ts)):
            raise ValueError(f"{name}.t_switch must be finite, got {ts}")
        if not np.all(np.isfinite(vals)):
            bad = np.argwhere(~np.isfinite(vals))[0]
            raise ValueError(f"{name}.values must be finite: row {bad[0]}, column {bad[1]} is {vals[tuple(bad)]}")
        if np.any(np.diff(ts) < 0):
            raise ValueError(f"{name}.t_switch must be non-decreasing, got {ts}")

    def value_at(self, t):
        idx = jnp.searchsorted(self.t_switch, t, side="right")
        return self.values[idx]

    def value_on_step(self, t):
        """The value on ``[t, next switch)`` without a search loop (right-continuous, as
        `value_at`; for the start of a solver step)."""
        return self.values[jnp.sum(self.t_switch <= t)]

    def __call__(self, t, y, model):
        return self.value_at(t)

    def held(self, t) -> Held:
        return Held(self.value_on_step(t))

    def jump_times(self):
        return self.t_switch

    @property
    def n_switch(self) -> int:
        return self.t_switch.shape[-1]

    def padded(self, n: int):
        """The same schedule with ``n`` switching instants (extra ones at `PAD_TIME`), so that
        schedules of different lengths share one compiled solve."""
        k = self.n_switch
        if n < k:
            raise ValueError(f"cannot pad a schedule with {k} switches to {n}")
        ts = jnp.concatenate([self.t_switch, PAD_TIME + jnp.arange(n - k, dtype=float)])
        vals = jnp.concatenate([self.values, jnp.repeat(self.values[-1:], n - k, axis=0)])
        return eqx.tree_at(lambda s: (s.t_switch, s.values), self, (ts, vals))


class DutySchedule(PiecewiseConstant):
    """Piecewise-constant duties [md_sl, md_bl, md_se, md_be] [-]. Validated: IC3, IC1."""

    allow_ic1: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        super().__check_init__()
        if not is_concrete(self.values):
            return
        vals, ts = np.asarray(self.values), np.asarray(self.t_switch)
        if vals.shape[-1] != 4:
            raise ValueError(f"DutySchedule.values needs 4 columns [sl, bl, se, be], got {vals.shape}")
        if np.any(vals < 0) or np.any(vals > 1):
            r, col = np.argwhere((vals < 0) | (vals > 1))[0]
            raise ValueError(
                f"duty md_{list(VALVE_INDEX)[col]} = {vals[r, col]} on interval {r} is outside IC3 [0, 1]"
            )
        if not self.allow_ic1:
            clash = (vals[:, :2].max(axis=1) > 0) & (vals[:, 2:].max(axis=1) > 0)
            if np.any(clash):
                r = int(np.argmax(clash))
                t_a = ts[r - 1] if r > 0 else -np.inf
                t_b = ts[r] if r < len(ts) else np.inf
                raise ValueError(
                    f"IC1 violated: load and exhaust valves open together on [{t_a}, {t_b}) s "
                    f"(duties {vals[r].tolist()}); pass allow_ic1=True to override"
                )

    @classmethod
    def constant(cls, md: Sequence[float] | Array, allow_ic1: bool = False) -> "DutySchedule":
        """Duties held constant (one zero-order-hold interval of a sampled-data loop)."""
        return cls(jnp.zeros((0,)), jnp.reshape(jnp.asarray(md, dtype=float), (1, 4)), allow_ic1=allow_ic1)

    @classmethod
    def from_pulses(cls, pulses: Mapping[str, Sequence[tuple[float, float]]], duty: float = 1.0,
                    pad_to: int | None = None) -> "DutySchedule":  # fmt: skip
        """Build from on-intervals per valve, e.g. ``{"sl": [(0.05, 0.25)], "bl": [(0.05, 0.25)]}``.

        Each valve is at ``duty`` on its ``[t_on, t_off)`` intervals and 0 elsewhere.
        """
        for v in pulses:
            if v not in VALVE_INDEX:
                raise ValueError(f"unknown valve {v!r}; valves are {list(VALVE_INDEX)}")
        edges = sorted({t for ivs in pulses.values() for iv in ivs for t in iv})
        # Value on each interval: evaluate at interval midpoints (and before the first edge).
        probes = [edges[0] - 1.0] + [0.5 * (a + b) for a, b in zip(edges[:-1], edges[1:])] + [edges[-1] + 1.0]
        rows = np.zeros((len(probes), 4))
        for v, ivs in pulses.items():
            for t_on, t_off in ivs:
                if not t_off > t_on:
                    raise ValueError(f"pulse of {v} must have t_off > t_on, got ({t_on}, {t_off})")
                for r, tp in enumerate(probes):
                    if t_on <= tp < t_off:
                        rows[r, VALVE_INDEX[v]] = duty
        sched = cls(np.asarray(edges, dtype=float), rows)
        return sched if pad_to is None else sched.padded(pad_to)


class MassFlowSchedule(PiecewiseConstant):
    """Piecewise-constant total valve mass flow sigma_v [kg/s] for M2 (values of shape (n+1, 1))."""

    def __call__(self, t, y, model):
        return self.value_at(t)[0]

    def held(self, t) -> Held:
        return Held(self.value_on_step(t)[0])

    @classmethod
    def constant(cls, sigma_v) -> "MassFlowSchedule":
        return cls(jnp.zeros((0,)), jnp.reshape(jnp.asarray(sigma_v, dtype=float), (1, 1)))


class IdealValveFlow(Input):
    """sigma_v = sigma_in - sigma_out of the ideal valves (3.17) under a duty schedule, on the
    model's own chamber pressure ``y[0]`` (M1's valve model driving M2)."""

    duty: Input  # a DutySchedule (or its `Held` value on one step)

    def __call__(self, t, y, model):
        from .physics.ideal_valves import ideal_valve_flows

        sigma_in, sigma_out = ideal_valve_flows(self.duty(t, y, model), y[0], model.params, model.smoothing)
        return sigma_in - sigma_out

    @property
    def is_constant(self) -> bool:
        return self.duty.is_constant

    def jump_times(self):
        return self.duty.jump_times()

    def held(self, t) -> "IdealValveFlow | None":
        duty = self.duty.held(t)
        return None if duty is None else IdealValveFlow(duty)


class MaxMassFlow(Input):
    """sigma_max(p_ch) (``direction=+1``, all load valves open) or sigma_min(p_ch) (``-1``)."""

    direction: int = eqx.field(static=True, default=1)
    is_constant: ClassVar[bool] = True

    def __check_init__(self):
        if self.direction not in (1, -1):
            raise ValueError(f"MaxMassFlow.direction must be +1 or -1, got {self.direction}")

    def __call__(self, t, y, model):
        from .physics.ideal_valves import mass_flow_limits

        lo, hi = mass_flow_limits(y[0], model.params, model.smoothing)
        return hi if self.direction == 1 else lo

    def held(self, t) -> "MaxMassFlow":
        return self


def adapt_to_model(inputs: Input, model) -> Input:
    """A duty schedule given to a mass-flow model (M2) becomes `IdealValveFlow`; a mass-flow
    input given to a duty model is an error."""
    if model.input_kind == "mass_flow" and isinstance(inputs, DutySchedule):
        return IdealValveFlow(inputs)
    if model.input_kind == "duty" and not isinstance(inputs, DutySchedule) and isinstance(
        inputs, (MassFlowSchedule, IdealValveFlow, MaxMassFlow)
    ):
        raise TypeError(f"model {model.name} takes valve duties, got a mass-flow input {type(inputs).__name__}")
    return inputs

"""Shared vocabulary of the control package: measurements, state estimates, reference samples,
commands, and the stroke scaling of Section 5.6.

Units are SI throughout: strokes [m], velocities [m/s], accelerations [m/s^2], pressures [Pa],
mass flows [kg/s], times [s]. Stroke percentages use ``X100`` = 10 mm as 100 % (0 % = 0 m),
MODEL.md 7.

The normal-form coordinates of Appendix B are z = [x_pst, v_pst, a_pst] (B.8)-(B.10): the
measured position is the first one (MODEL.md 8: C = [1 0 0]).
"""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..validation import as_float_array as _arr

X100 = 10e-3  # m, 100 % stroke of the control tests (Section 5.6, MODEL.md 7)
X_STAR = (2.8987e5, 0.0, 6.071e-3)  # (B.2): [p_ch Pa, v_pst m/s, x_pst m], linearisation point

Scalar = Float[Array, ""]


class Measurement(eqx.Module):
    """What the controller sees at a sample, (2.69)-(2.71) reduced to what Chapter 5 uses.

    Attributes:
        t: sample time [s]; x_pst: measured stroke [m] (noise included);
        p_ch: measured chamber pressure [Pa]; U_sup: supply voltage [V];
        p_sup: supply pressure [Pa].
    """

    t: Scalar
    x_pst: Scalar
    p_ch: Scalar
    U_sup: Scalar
    p_sup: Scalar


class Estimate(eqx.Module):
    """State used by the position controllers: normal form z = [x, v, a] (B.8)-(B.10) plus p_ch.

    Attributes:
        x: stroke [m]; v: velocity [m/s]; a: acceleration [m/s^2]; p_ch: pressure [Pa].
    """

    x: Scalar
    v: Scalar
    a: Scalar
    p_ch: Scalar

    @property
    def z(self) -> Float[Array, "3"]:
        return jnp.stack([self.x, self.v, self.a])


class RefSample(eqx.Module):
    """The reference x_d and its first three time derivatives at one instant.

    Attributes:
        r [m], r1 [m/s], r2 [m/s^2], r3 [m/s^3] (the jumps of the test sequences have no
        derivative; between jumps the sequences are piecewise linear, so r2 = r3 = 0).
    """

    r: Scalar
    r1: Scalar
    r2: Scalar
    r3: Scalar


class Command(eqx.Module):
    """A position controller's output at one sample.

    Attributes:
        sigma_raw: the unsaturated demand [kg/s]; sigma: saturated to [sigma_min, sigma_max]
        [kg/s]; sigma_min, sigma_max: the pressure-dependent limits (2.28), Section 5.3.2 [kg/s];
        s: the controller's auxiliary signal (sliding variable [m/s^2] for SMC, else 0).
    """

    sigma_raw: Scalar
    sigma: Scalar
    sigma_min: Scalar
    sigma_max: Scalar
    s: Scalar


class PositionController(eqx.Module):
    """Abstract: the position controller of Fig. 5.1 (LQ, H-infinity, sliding mode): from the
    state estimate, the reference and the measurement to a mass-flow demand every sample."""

    @abc.abstractmethod
    def init(self, est: Estimate, ref: RefSample) -> Any:
        """The controller's internal state at the first sample (a pytree; empty if none)."""

    @abc.abstractmethod
    def __call__(self, state, est: Estimate, ref: RefSample, meas: Measurement, Ts) -> tuple[Command, Any]:
        """``(command, next state)`` at one sample; ``Ts`` the sample time [s]."""


class Estimator(eqx.Module):
    """Abstract: the state estimate the position controller uses (the true state or an observer)."""

    @abc.abstractmethod
    def init(self, meas: Measurement, Ts) -> Any:
        """The estimator's internal state at the first sample."""

    @abc.abstractmethod
    def __call__(self, state, meas: Measurement, truth: Estimate, Ts) -> tuple[Estimate, Any]:
        """``(estimate, next state)`` from the measurement (``truth``: the plant's own state,
        for full-state feedback)."""


class Allocator(eqx.Module):
    """Abstract: the mass-flow controller of Fig. 5.1, turning a demand sigma_v [kg/s] into the
    plant's input over one interval (a mass-flow schedule for M2, PWM valve commands for M1/M0)."""

    @abc.abstractmethod
    def __call__(self, sigma, meas: Measurement, t0, T) -> tuple[Any, Any]:
        """``(input schedule on [t0, t0 + T], valve command)``."""


def percent(x) -> Array:
    """Stroke [m] -> % of X100."""
    return 100.0 * jnp.asarray(x) / X100


def flow_limits(model, p_ch, p_sup):
    """(sigma_min(p), sigma_max(p)) [kg/s] (2.28), Section 5.3.2, of the controller's design model
    (all ideal valves of one direction open) at measured chamber and supply pressures [Pa]."""
    import equinox as eqx

    from ..physics.ideal_valves import mass_flow_limits

    params = eqx.tree_at(lambda p: p.disturbances.p_sup, model.params, jnp.asarray(p_sup, dtype=float))
    return mass_flow_limits(p_ch, params, model.smoothing)


def saturate(sigma, lo, hi):
    """sigma clipped to [lo, hi] [kg/s]."""
    return jnp.clip(sigma, lo, hi)

"""The action codings of the clutch env: how an agent's action becomes valve commands.

One `equinox.Module` per coding, each a final subclass of the abstract `ActionCoding`: its space
(``dim``, ``low``, ``high``, ``n_discrete``), the models it drives (``models``) and its
``decode``. `envs.core.ClutchCore` takes a coding or its name (``action="duty"``; `as_coding`).

Common contract of the continuous codings: out-of-range actions are **clipped** to the box
(documented, not rejected: Gaussian policies sample outside it); NaN entries are replaced by 0
(all valves closed) and flagged ``bad``. On M1 with ``pwm=False`` (`Context.proportional`) a
duty scales the valve's flow over the whole interval (M1's proportional valve, (3.12)-(3.13),
smooth in the action) instead of being an on/off pulse of length duty x T.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from epcjax.control.base import flow_limits
from epcjax.control.loop import ValveCommand
from epcjax.control.massflow import COMBINATIONS
from epcjax.models import make_model
from epcjax.params import Params, default_params

from .params import RESOLUTION, TS


class Context(NamedTuple):
    """What a decode may read besides the action.

    Attributes:
        meas: the measurement at t_k: dict x [m], p (p_ch) [Pa], p_sup [Pa], U (U_sup) [V].
        plant: this episode's plant parameters (valve flow areas A_eff).
        model: ``"m0"``, ``"m1"`` or ``"m2"``.
        pwm: M1: duties as on/off pulses (True) or proportional flows (False).
    """

    meas: dict
    plant: Params
    model: str
    pwm: bool = True

    @property
    def proportional(self) -> bool:
        """M1 driven by proportional duties (`epcjax.inputs.DutySchedule`) instead of PWM pulses."""
        return self.model == "m1" and not self.pwm


class Decoded(NamedTuple):
    """The result of a decode.

    Attributes:
        sigma: demanded chamber mass flow sigma_v [kg/s] (``"sigma"``, ``"flow"``), else None.
        command: the interval's `ValveCommand` (closed on M2).
        duty: (4,) duties [sl, bl, se, be] in [0, 1] before the 1 us rounding.
        applied: the applied action in the coding's ``applied_names`` encoding (observed as
            ``prev_action``).
        ic1: the action asked for load and exhaust at once and was projected (bool).
        bad: the action was not finite / not a valid index (bool).
    """

    sigma: Float[Array, ""] | None
    command: ValveCommand
    duty: Float[Array, "4"]
    applied: Float[Array, " p"]
    ic1: Bool[Array, ""]
    bad: Bool[Array, ""]


class ActionCoding(eqx.Module):
    """Abstract: an action space and its decoding into valve commands.

    Subclasses set the class variables and implement `decode`; `modulate` (identity here) may
    rewrite the action and a carried mass debt before the decode. Codings are static parts of the
    env (hashable, no array leaves); ``name`` is the string the edges (Gymnasium kwargs) use.

    Class variables:
        name: the string of ``ClutchCore(action=...)``.
        models: the plants it drives.
        dim: entries of the action vector (a discrete index: 1).
        low, high: (dim,) box of the action [-].
        applied_names: the entries of the applied action (``prev_action``, observed).
        n_discrete: number of choices of a discrete coding; None for a continuous box.
    """

    name: eqx.AbstractClassVar[str]
    models: eqx.AbstractClassVar[tuple[str, ...]]
    dim: eqx.AbstractClassVar[int]
    low: eqx.AbstractClassVar[np.ndarray]
    high: eqx.AbstractClassVar[np.ndarray]
    applied_names: eqx.AbstractClassVar[tuple[str, ...]]
    n_discrete: ClassVar[int | None] = None

    @abc.abstractmethod
    def decode(self, action, ctx: Context) -> Decoded:
        """The valve command of ``action`` (pure, jit and vmap)."""

    def modulate(self, action, ctx: Context, debt, params) -> tuple[Any, Float[Array, ""]]:
        """``(action, debt)`` to decode, from the agent's action and the carried debt [kg]
        (``state.flow_debt``); ``params`` the `EnvParams`. Identity unless overridden."""
        return action, debt

    @property
    def is_discrete(self) -> bool:
        return self.n_discrete is not None

    @property
    def applied_dim(self) -> int:
        return len(self.applied_names)

    def clip(self, action) -> tuple[Float[Array, " dim"], Bool[Array, ""]]:
        """``(a, bad)``: the action as a (dim,) float vector, non-finite entries set to 0 (``bad``),
        clipped to [low, high]."""
        a = jnp.asarray(action, dtype=float).reshape(self.dim)
        bad = jnp.any(~jnp.isfinite(a))
        a = jnp.where(jnp.isfinite(a), a, 0.0)
        return jnp.clip(a, self.low, self.high), bad



_NO = False
_VALVES = ("sl", "bl", "se", "be")


class Sigma(ActionCoding):
    """a in [-1, 1] -> sigma_v = a sigma_max(p) for a >= 0, |a| sigma_min(p) for a < 0, with the
    limits (2.28) at the measured p_ch, p_sup (Section 5.3.2); M2's mass-flow input."""

    name: ClassVar[str] = "sigma"
    models: ClassVar[tuple[str, ...]] = ("m2",)
    dim: ClassVar[int] = 1
    low: ClassVar[np.ndarray] = np.full(1, -1.0)
    high: ClassVar[np.ndarray] = np.ones(1)
    applied_names: ClassVar[tuple[str, ...]] = ("a",)

    def decode(self, action, ctx: Context) -> Decoded:
        a, bad = self.clip(action)
        sigma, _, _ = flow_of_action(a[0], ctx.meas)
        return Decoded(sigma, ValveCommand.closed(), jnp.zeros(4), a, jnp.asarray(_NO), bad)


class Duty(ActionCoding):
    """Duty cycles [sl, bl, se, be] in [0, 1]^4 of one PWM period T = Ts: each valve with a > 0
    opens at the interval start and closes after t_s = a T (1 us resolution, Section 5.4.2).

    IC1 by **projection**: if a load and an exhaust duty are both > 0, the direction with the
    larger commanded flow area (a_sl A_s + a_bl A_b against a_se A_s + a_be A_b; load on a tie)
    is kept and the other set to 0; ``ic1`` is flagged. The applied action is the projected duty.
    """

    name: ClassVar[str] = "duty"
    models: ClassVar[tuple[str, ...]] = ("m0", "m1")
    dim: ClassVar[int] = 4
    low: ClassVar[np.ndarray] = np.zeros(4)
    high: ClassVar[np.ndarray] = np.ones(4)
    applied_names: ClassVar[tuple[str, ...]] = _VALVES

    def decode(self, action, ctx: Context) -> Decoded:
        a, bad = self.clip(action)
        A_s, A_b = ctx.plant.small.A_eff, ctx.plant.big.A_eff
        load = a[0] * A_s + a[1] * A_b
        exh = a[2] * A_s + a[3] * A_b
        # IC1 is decided on the duties, not on the flow areas: a tiny duty times an area of ~1e-6
        # m^2 underflows to a subnormal, which XLA flushes to zero
        ic1 = jnp.any(a[:2] > 0) & jnp.any(a[2:] > 0)
        keep_load = load >= exh
        duty = jnp.where(ic1, jnp.where(keep_load, a * jnp.array([1.0, 1, 0, 0]), a * jnp.array([0.0, 0, 1, 1])), a)
        return Decoded(None, pwm_command(duty), duty, duty, ic1, bad)


class Discrete(ActionCoding):
    """An index 0..6 into the seven IC1-admissible valve combinations of Fig. 5.8
    (`epcjax.control.massflow.COMBINATIONS`), held open for the whole interval.

    Non-integer indices are rounded; indices outside [0, 7) are clamped to the nearest valid one
    and flagged ``bad``. The applied action is the (4,) on-pattern.
    """

    name: ClassVar[str] = "discrete"
    models: ClassVar[tuple[str, ...]] = ("m0", "m1")
    dim: ClassVar[int] = 1
    low: ClassVar[np.ndarray] = np.zeros(1)
    high: ClassVar[np.ndarray] = np.full(1, len(COMBINATIONS) - 1.0)
    applied_names: ClassVar[tuple[str, ...]] = _VALVES
    n_discrete: ClassVar[int | None] = len(COMBINATIONS)

    def decode(self, action, ctx: Context) -> Decoded:
        a = jnp.asarray(action).reshape(())
        bad = ~((a >= 0) & (a < self.n_discrete))
        j = jnp.clip(jnp.round(a), 0, self.n_discrete - 1).astype(jnp.int32)
        on = jnp.asarray(COMBINATIONS)[j]
        return Decoded(None, ValveCommand(on=on, t_off=on * TS), on, on, jnp.asarray(_NO), bad)


class Signed(ActionCoding):
    """a in [-1, 1]: the fraction |a| of one direction's full flow area A_s + A_b (load for
    a > 0, exhaust for a < 0), small valve first (`signed_to_duty`; the order of the dynamic
    decomposition, Section 5.4.2). IC1 holds by construction."""

    name: ClassVar[str] = "signed"
    models: ClassVar[tuple[str, ...]] = ("m0", "m1")
    dim: ClassVar[int] = 1
    low: ClassVar[np.ndarray] = np.full(1, -1.0)
    high: ClassVar[np.ndarray] = np.ones(1)
    applied_names: ClassVar[tuple[str, ...]] = ("a",)

    def decode(self, action, ctx: Context) -> Decoded:
        a, bad = self.clip(action)
        duty = signed_to_duty(a[0], ctx.plant.small.A_eff, ctx.plant.big.A_eff)
        return Decoded(None, pwm_command(duty), duty, a, jnp.asarray(_NO), bad)


class Flow(ActionCoding):
    """a in [-1, 1] scaled like `Sigma` to a demanded sigma_v, which the dynamic decomposition of
    the control package (`DynamicDecomposition`, Section 5.4.2: PWM on-times from the valve
    characteristics (5.22); the packaged M0 measurement on M0, the ideal characteristic on M1)
    turns into valve commands: the agent is the position controller of Fig. 5.1. On M1 with
    ``pwm=False`` the proportional duties of `flow_to_duty` instead.

    `modulate` with ``EnvParams.pulse_fraction = f > 0``: the demand first passes a sigma-delta
    modulator (`epcjax.control.massflow.accumulate_pulses`, not in the thesis): the demanded mass
    accumulates in the debt [kg] and a pulse is commanded only once it exceeds
    ``f Ts max(sigma_max, |sigma_min|)``, then for the whole accumulated mass. ``f = 0`` (the
    default) and non-finite actions pass unchanged.
    """

    name: ClassVar[str] = "flow"
    models: ClassVar[tuple[str, ...]] = ("m0", "m1")
    dim: ClassVar[int] = 1
    low: ClassVar[np.ndarray] = np.full(1, -1.0)
    high: ClassVar[np.ndarray] = np.ones(1)
    applied_names: ClassVar[tuple[str, ...]] = ("a",)

    def decode(self, action, ctx: Context) -> Decoded:
        from epcjax.control.base import Measurement
        from epcjax.control.massflow import DynamicDecomposition, ideal_lut, load_lut

        a, bad = self.clip(action)
        sigma, _, _ = flow_of_action(a[0], ctx.meas)
        no = jnp.asarray(_NO)
        if ctx.proportional:
            duty = flow_to_duty(sigma, ctx.meas["p"], ctx.meas["p_sup"])
            return Decoded(sigma, pwm_command(duty), duty, a, no, bad)
        m = ctx.meas
        meas = Measurement(t=jnp.zeros(()), x_pst=m["x"], p_ch=m["p"], U_sup=m["U"], p_sup=m["p_sup"])
        lut = load_lut() if ctx.model == "m0" else ideal_lut()
        cmd = DynamicDecomposition(lut=lut).command(sigma, meas, TS)
        return Decoded(sigma, cmd, cmd.duty(TS), a, no, bad)

    def modulate(self, action, ctx: Context, debt, params):
        from epcjax.control.massflow import accumulate_pulses

        a = jnp.asarray(action, dtype=float).reshape(1)
        ok = jnp.all(jnp.isfinite(a))
        a0 = jnp.clip(jnp.where(ok, a[0], 0.0), -1.0, 1.0)
        sigma, lo, hi = flow_of_action(a0, ctx.meas)
        sigma_cmd, debt_new = accumulate_pulses(sigma, debt, lo, hi, params.pulse_fraction, TS)
        a_cmd = action_of_flow(sigma_cmd, lo, hi)
        on = (params.pulse_fraction > 0) & ok
        return jnp.where(on, a_cmd[None], a), jnp.where(on, debt_new, debt)


CODINGS: dict[str, type[ActionCoding]] = {c.name: c for c in (Sigma, Duty, Discrete, Signed, Flow)}


def actions_of(model: str) -> tuple[str, ...]:
    """The names of the built-in codings that drive ``model``."""
    return tuple(name for name, c in CODINGS.items() if model in c.models)


def as_coding(action: str | ActionCoding) -> ActionCoding:
    """The coding of a name in `CODINGS` (``"sigma"``, ``"duty"``, ``"discrete"``, ``"signed"``,
    ``"flow"``) or ``action`` itself."""
    if isinstance(action, ActionCoding):
        return action
    if isinstance(action, str) and action in CODINGS:
        return CODINGS[action]()
    raise ValueError(f"action must be one of {tuple(CODINGS)} or an ActionCoding, got {action!r}")


# --- the maps the codings share --------------------------------------------------------------


def flow_of_action(a, meas: dict):
    """(sigma_v [kg/s], sigma_min, sigma_max) of a `Sigma`/`Flow` action a in [-1, 1]: a sigma_max(p)
    for a >= 0, |a| sigma_min(p) below, with the limits (2.28) at the measured p_ch, p_sup
    (Section 5.3.2)."""
    lo, hi = flow_limits(make_model("m2"), meas["p"], meas["p_sup"])
    return jnp.where(a >= 0, a * hi, -a * lo), lo, hi


def action_of_flow(sigma, sigma_min, sigma_max):
    """The `Sigma`/`Flow` action that decodes to sigma_v [kg/s] (the inverse of `flow_of_action`):
    sigma / sigma_max for sigma >= 0, sigma / |sigma_min| below.

    The denominator is selected before dividing: at p_ch = p_amb the exhaust limit sigma_min is
    0, and a division in an unselected branch (0/0) would put NaN into gradients through here."""
    return sigma / jnp.maximum(jnp.where(sigma >= 0, sigma_max, -sigma_min), 1e-12)


def pwm_command(duty) -> ValveCommand:
    """PWM command of duties [sl, bl, se, be]: open at the interval start, closed after the
    on-time duty T rounded to the 1 us resolution (Section 5.4.2)."""
    t_off = jnp.round(duty * TS / RESOLUTION) * RESOLUTION
    return ValveCommand(on=(t_off > 0).astype(float), t_off=t_off)


def flow_to_duty(sigma, p_ch, p_sup) -> Float[Array, "4"]:
    """Proportional (M1, ``pwm=False``) duties that realise sigma_v [kg/s] with the fully open
    ideal-valve flows (2.28) at the measured pressures, small valve first (Section 5.4.2's order,
    without its 1 us rounding and dead band, so differentiable)."""
    from epcjax.control.massflow import valve_max_flows

    s = valve_max_flows(default_params("m1"), p_ch, p_sup)
    load = sigma >= 0
    demand = jnp.abs(sigma)
    s_small = jnp.where(load, s[0], s[2])
    s_big = jnp.where(load, s[1], s[3])
    d_s = jnp.clip(demand / s_small, 0.0, 1.0)
    d_b = jnp.clip((demand - s_small) / s_big, 0.0, 1.0)
    return _direction(load, d_s, d_b)


def signed_to_duty(a, A_s, A_b) -> Float[Array, "4"]:
    """The `Signed` action a in [-1, 1] -> duties [sl, bl, se, be]: |a| is the fraction of the
    direction's full flow area A_s + A_b, the small valve first: duty |a| (A_s + A_b)/A_s on the
    small valve up to |a| = A_s/(A_s + A_b), the big valve the rest."""
    f = jnp.abs(a) * (A_s + A_b)
    d_s = jnp.clip(f / A_s, 0.0, 1.0)
    d_b = jnp.clip((f - A_s) / A_b, 0.0, 1.0)
    return _direction(a >= 0, d_s, d_b)


def _direction(load, d_small, d_big) -> Float[Array, "4"]:
    """[d_small, d_big, 0, 0] for ``load``, else [0, 0, d_small, d_big]."""
    pair = jnp.stack([d_small, d_big])
    z = jnp.zeros(2)
    return jnp.where(load, jnp.concatenate([pair, z]), jnp.concatenate([z, pair]))

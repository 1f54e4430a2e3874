"""`ClutchCore`: the clutch actuator as a pure environment (``reset``/``transition``/``step``).

The sampled-data closed loop of `epcjax.control.loop` with the agent in the controller's seat
(Fig. 5.1): every Ts = 5 ms the agent reads the measured outputs and the reference and commands
the valves; the metered plant (`Metered`: the mass through each valve, for the air cost) is
integrated over the interval under a zero-order hold.

    core = ClutchCore(model="m1", action="duty"); params = core.default_params()
    obs, state = core.reset(key, params)
    obs, state, reward, terminated, truncated, info = core.step(key, state, action, params)

The pieces: actions `envs.actions`, observations and sensors `envs.observations`, rewards
`envs.rewards`, per-episode draws `envs.randomisation`, params and state `envs.params`, the
auto-reset `envs.base.Environment`.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

import epcjax  # noqa: F401  (float64)
from epcjax.control.loop import ValveCommand, plant_step, rest_state
from epcjax.inputs import DutySchedule, MassFlowSchedule
from epcjax.models import Metered, make_model
from epcjax.params import Params, default_params
from epcjax.smoothing import DEFAULT, Smoothing
from epcjax.solvers import check_queue, rk4_interval, split_interval

from .actions import ActionCoding, Context, Decoded, actions_of, as_coding
from .base import Environment
from .observations import (IdealSensor, Sensor, UniformNoise, lowpass_error, meas_dict, meas_vector, measured_error,
                           obs_names, observe)
from .params import MODELS, TS, EnvParams, EnvState, fast_config
from .randomisation import DomainRandomisation, NominalPlant, PlantSampler, episode_length, episode_reference
from .randomisation import initial_stroke
from .rewards import actuations, band_excess, load_air, overshoot, overshoot_peak, reward, tracking_error

# the names of the env's surface that callers import from `envs.core`
from .actions import action_of_flow, flow_to_duty, signed_to_duty  # noqa: F401
from .observations import I_SCALE, NOISE_AMPLITUDE, OBS_BOUND, P_REF  # noqa: F401
from .params import REF_MODES, RESOLUTION  # noqa: F401

ACTIONS = {m: actions_of(m) for m in MODELS}
INTEGRATORS = ("auto", "adaptive", "rk4", "split")


def _f(v):
    return jnp.asarray(v, dtype=float)


class ClutchCore(Environment):
    """The static description of a clutch environment (all fields static: one compile each).

    Attributes:
        model: ``"m0"``, ``"m1"`` or ``"m2"``.
        action: an `envs.actions.ActionCoding` or its name (`ACTIONS` lists the built-in ones
            each model accepts: ``"sigma"`` on M2; ``"duty"``, ``"discrete"``, ``"signed"``,
            ``"flow"`` on M1/M0).
        pwm: M1 only: duties as on/off pulses (True) or as proportional flow (False).
        n_preview: reference samples in the observation (current one included) [-].
        preview_stride: spacing of the preview samples in control intervals [-].
        currents: append the four valve currents to the observation (M0; zeros otherwise).
        error_lowpass: time constant [s] of a low-pass of the measured tracking error appended to
            the observation (`envs.observations.lowpass_error`); 0 (the default): none.
        integrator: ``"auto"`` (the default: ``"rk4"`` on M2, ``"split"`` on M0, ``"adaptive"``
            on M1), ``"adaptive"`` (`plant_step` with ``params.config``), ``"split"`` (M0 only:
            `epcjax.solvers.split_interval`, the valve blocks integrated apart from the
            chamber/piston block with ``params.config``'s solver and tolerances;
            ``info["solver_steps"]`` is then the chamber block's steps plus the most any valve
            block took; docs/performance.md) or ``"rk4"`` (M2 only: `rk4_interval` with
            ``rk4_substeps`` per interval, the input held at its value at the interval's start;
            docs/rl.md). The resolved value is `integrator_kind`.
        rk4_substeps: RK4 steps per 5 ms interval [-].
        queue: the split integrator only: ``None`` (the default), or under vmap the batch's valve
            and chamber blocks on work queues of ceil(``queue`` B) and ceil(``queue`` B / 4)
            lanes (`epcjax.solvers.split_interval`'s ``queue``: each lane takes the next block
            when its own is done, instead of every vmapped loop running until the batch's
            slowest block is done; the same steps, results equal to rounding). Forward only: a
            core that reverse-mode AD differentiates (BPTT) keeps ``None``. `ClutchVectorEnv`
            sets 1.0 on M0 (docs/performance.md).
        n_sub: plant samples per interval in ``info["x_fine"]`` (t_k + i Ts/n_sub, i < n_sub) [-].
        sensor: the measurement (`envs.observations.Sensor`; default noise of ``params.noise``
            on the exact outputs).
        plant_sampler: the episode's plant (`envs.randomisation.PlantSampler`; default domain
            randomisation of strength ``params.randomize`` around ``params.plant``).

    A solver failure (diffrax result != 0 or a non-finite state) ends the episode as truncated
    with ``info["failure"] = True``; the state is held at its last finite value, so no NaN leaves
    the core.
    """

    model: str = eqx.field(static=True, default="m1")
    action: ActionCoding = eqx.field(static=True, default="duty", converter=as_coding)
    pwm: bool = eqx.field(static=True, default=True)
    n_preview: int = eqx.field(static=True, default=5)
    preview_stride: int = eqx.field(static=True, default=4)
    currents: bool = eqx.field(static=True, default=False)
    error_lowpass: float = eqx.field(static=True, default=0.0)
    integrator: str = eqx.field(static=True, default="auto")
    rk4_substeps: int = eqx.field(static=True, default=5)
    queue: float | None = eqx.field(static=True, default=None)
    n_sub: int = eqx.field(static=True, default=1)
    sensor: Sensor = eqx.field(static=True, default=UniformNoise(IdealSensor()))
    plant_sampler: PlantSampler = eqx.field(static=True, default=DomainRandomisation(NominalPlant()))

    def __check_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {self.model!r}")
        if self.model not in self.action.models:
            raise ValueError(f"action {self.action.name!r} is not available on {self.model.upper()}; "
                             f"allowed: {ACTIONS[self.model]}")  # fmt: skip
        if self.n_preview < 1 or self.preview_stride < 1:
            raise ValueError(f"n_preview and preview_stride must be >= 1, got {self.n_preview}, {self.preview_stride}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be 'auto', 'adaptive', 'rk4' or 'split', got {self.integrator!r}")
        if self.integrator == "rk4" and self.model != "m2":
            raise ValueError(f"integrator='rk4' is for the non-stiff M2 only (M0/M1 are stiff), got model {self.model!r}")
        if self.integrator == "split" and self.model != "m0":
            raise ValueError(f"integrator='split' splits M0's valve blocks off and is for M0 only, got model {self.model!r}")
        if self.n_sub < 1:
            raise ValueError(f"n_sub must be >= 1, got {self.n_sub}")
        tau = self.error_lowpass
        if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not (math.isfinite(tau) and tau >= 0):
            raise ValueError(f"error_lowpass must be a time constant in [0, inf) s (0: none), got {tau!r}")
        check_queue(self.queue, per="env")
        if self.queue is not None and self.integrator_kind != "split":
            raise ValueError(f"queue is for the split integrator (M0), not {self.integrator_kind!r} ({self.model.upper()})")
        if self.rk4_substeps < 1:
            raise ValueError(f"rk4_substeps must be >= 1, got {self.rk4_substeps}")
        if self.integrator_kind == "rk4" and self.rk4_substeps % self.n_sub != 0:
            raise ValueError(f"with integrator='rk4' (the M2 default), rk4_substeps ({self.rk4_substeps}) must be a "
                             f"multiple of n_sub ({self.n_sub}): the fine samples are RK4 step ends; change "
                             f"rk4_substeps or pass integrator='adaptive'")  # fmt: skip

    @property
    def integrator_kind(self) -> str:
        """``"rk4"``, ``"split"`` or ``"adaptive"``: what ``integrator`` resolves to for this model."""
        if self.integrator == "auto":
            return {"m2": "rk4", "m0": "split"}.get(self.model, "adaptive")
        return self.integrator

    # --- spaces ---------------------------------------------------------------------------

    @property
    def action_dim(self) -> int:
        """Action vector size (1 for sigma/signed/flow and the discrete index, 4 for duty)."""
        return self.action.dim

    @property
    def n_discrete(self) -> int | None:
        """Choices of a discrete coding (7 for ``"discrete"``); None for a continuous one."""
        return self.action.n_discrete

    @property
    def action_low(self) -> np.ndarray:
        return np.array(self.action.low, dtype=float)

    @property
    def action_high(self) -> np.ndarray:
        return np.array(self.action.high, dtype=float)

    @property
    def obs_dim(self) -> int:
        return (5 + self.n_preview + 1 + self.action.applied_dim + (4 if self.currents else 0)
                + (1 if self.error_lowpass > 0 else 0))  # fmt: skip

    def obs_names(self) -> tuple[str, ...]:
        return obs_names(self.n_preview, self.preview_stride, self.action.applied_names, self.currents,
                         self.error_lowpass)  # fmt: skip

    def default_params(self, **kw) -> EnvParams:
        """`EnvParams` with MODEL.md's plant for this model and `fast_config`; ``kw`` override."""
        p = EnvParams(plant=default_params(self.model), config=fast_config(self.model))
        return p.replace(**kw) if kw else p

    def plant_model(self, plant: Params, smoothing: Smoothing = DEFAULT):
        return make_model(self.model, params=plant, smoothing=smoothing)

    # --- reset ----------------------------------------------------------------------------

    def sample_plant(self, key: PRNGKeyArray, params: EnvParams) -> Params:
        """The episode's plant parameters (``plant_sampler``)."""
        return self.plant_sampler(key, params)

    def sample_reference(self, key: PRNGKeyArray, params: EnvParams):
        """The episode's reference (`envs.randomisation.episode_reference`)."""
        return episode_reference(key, params)

    def reset(self, key: PRNGKeyArray, params: EnvParams):
        """``(obs, state)``: the plant at rest at the reference's initial stroke (pure)."""
        k_plant, k_ref, k_x0, k_noise, k_len = jax.random.split(key, 5)
        plant_p = self.sample_plant(k_plant, params)
        ref = self.sample_reference(k_ref, params)
        x0 = initial_stroke(k_x0, ref, params)
        plant = self.plant_model(plant_p, params.smoothing)
        y = jnp.concatenate([rest_state(plant, x0), jnp.zeros(4)])
        meas = self.sensor(plant, y, k_noise, params)
        z4 = jnp.zeros(4)
        state = EnvState(
            k=jnp.asarray(0, jnp.int32), y=y, plant=plant_p, ref=ref, x_prev=meas["x"],
            prev_action=jnp.zeros(self.action.applied_dim), on=z4, t_off=z4, ret=_f(0.0),
            n_act=jnp.asarray(0, jnp.int32), air=_f(0.0), n_ic1=jnp.asarray(0, jnp.int32),
            failed=jnp.asarray(False), obs=jnp.zeros(self.obs_dim, jnp.float32), meas=meas_vector(meas),
            horizon=episode_length(k_len, params), flow_debt=_f(0.0),
            # the filter starts settled on the first measured error
            e_lowpass=measured_error(ref, 0, meas) if self.error_lowpass > 0 else _f(0.0),
            overshoot_peak=overshoot(ref, 0.0, y[plant.state_names.index("x_pst")]),
        )  # fmt: skip
        obs = self._observe(state, meas)
        return obs, eqx.tree_at(lambda s: s.obs, state, obs)

    def _observe(self, state: EnvState, meas: dict) -> Float[Array, " o"]:
        return observe(state, meas, self.n_preview, self.preview_stride, self.currents, self.error_lowpass)

    # --- actions and the plant interval ---------------------------------------------------

    def decode_action(self, action, meas: dict, plant_p: Params) -> Decoded:
        """``action`` -> `Decoded` ``(sigma, command, duty, applied, ic1, bad)`` of ``self.action``
        at the measurement ``meas`` (dict x, p, p_sup, U) on the plant ``plant_p``."""
        return self.action.decode(action, Context(meas, plant_p, self.model, self.pwm))

    def _inputs(self, sigma, cmd: ValveCommand, duty, t0):
        """The plant input over the interval: M2's held sigma_v, M1's proportional duties
        (``pwm=False``) or the PWM pulses of ``cmd``."""
        if self.model == "m2":
            return MassFlowSchedule.constant(sigma)
        if self.model == "m1" and not self.pwm:
            return DutySchedule.constant(duty, allow_ic1=True)
        return cmd.to_schedule(t0, TS)

    def _advance(self, metered: Metered, inputs, cmd: ValveCommand, y, t0, params: EnvParams):
        """``(y1, result_code, num_steps, y_fine (n_sub, n_y))`` over [t0, t0 + Ts] with the
        resolved integrator."""
        if self.integrator_kind == "split":
            y1, fine = split_interval(metered.inner, cmd.on, cmd.t_off, y, TS, config=params.config,
                                      n_sub=self.n_sub, meters=True, queue=self.queue)  # fmt: skip
            return y1, fine["result_code"], fine["num_steps"], fine["y"]
        if self.integrator_kind == "rk4":
            y1, code, n, ys = rk4_interval(metered, inputs, y, t0, TS, self.rk4_substeps, save=self.n_sub > 1)
            if self.n_sub == 1:
                return y1, code, n, y[None]
            # fine samples at t0 + i Ts / n_sub: the state after i (rk4_substeps / n_sub) steps
            every = self.rk4_substeps // self.n_sub
            fine = jnp.concatenate([y[None], ys[: self.rk4_substeps - 1]])[::every]
            return y1, code, n, fine
        y1, fine = plant_step(metered, inputs, y, t0, jnp.asarray(TS), self.n_sub, params.config)
        return y1, fine["result_code"], fine["num_steps"], fine["y"]

    # --- transition -----------------------------------------------------------------------

    def transition(self, key: PRNGKeyArray, state: EnvState, action, params: EnvParams):
        """One control interval without the auto-reset (pure; what BPTT differentiates).

        Returns ``(obs, state, reward, terminated, truncated, info)`` of the interval. ``info``:
        the reward terms (`envs.rewards.reward`), ``failure``, ``ic1_violation``, ``bad_action``,
        ``actuations``, ``air_kg``, ``tracking_error``, ``solver_steps``, t, x_ref, x_pst, p_ch at
        t_{k+1}, the valve command (``valves_on``, ``t_off``), ``sigma``, the episode totals
        (``episode_*``), ``final_obs`` (the observation at t_{k+1}, kept by `step`'s auto-reset),
        ``done`` and ``x_fine`` (n_sub,).
        """
        plant = self.plant_model(state.plant, params.smoothing)
        metered = Metered(plant)
        n = plant.n_states
        ix, ip = plant.state_names.index("x_pst"), plant.state_names.index("p_ch")
        t0 = state.k.astype(float) * TS
        meas_now = meas_dict(state.meas)
        ctx = Context(meas_now, state.plant, self.model, self.pwm)
        action, debt = self.action.modulate(action, ctx, state.flow_debt, params)
        sigma, cmd, duty, applied, ic1, bad = self.action.decode(action, ctx)
        inputs = self._inputs(sigma, cmd, duty, t0)
        y1, code, n_steps, y_fine = self._advance(metered, inputs, cmd, state.y, t0, params)
        failure = (code != 0) | ~jnp.all(jnp.isfinite(y1))
        y1 = jnp.where(failure, state.y, y1)
        # costs
        t1 = t0 + TS
        x1 = y1[ix]
        e = tracking_error(state.ref, t1, x1)
        n_act = actuations(state.on, state.t_off, cmd.on)
        air = load_air(y1[n:] - state.y[n:])
        peak_before, peak = overshoot_peak(state.ref, t0, t1, state.overshoot_peak, x1)
        r, terms = reward(e, n_act, air, ic1, params, band_excess(state.ref, t1, x1), peak, peak_before)
        # next observation
        k1 = state.k + 1
        meas = self.sensor(plant, y1, key, params)
        e_lowpass = state.e_lowpass
        if self.error_lowpass > 0:
            e_lowpass = lowpass_error(e_lowpass, measured_error(state.ref, k1, meas), self.error_lowpass)
        nxt = EnvState(
            k=k1, y=y1, plant=state.plant, ref=state.ref, x_prev=meas_now["x"], prev_action=applied,
            on=cmd.on, t_off=cmd.t_off, ret=state.ret + r, n_act=state.n_act + n_act,
            air=state.air + air, n_ic1=state.n_ic1 + ic1.astype(jnp.int32), failed=failure, obs=state.obs,
            meas=meas_vector(meas), horizon=state.horizon, flow_debt=debt, e_lowpass=e_lowpass,
            overshoot_peak=peak,
        )  # fmt: skip
        obs = self._observe(nxt, meas)
        nxt = eqx.tree_at(lambda s: s.obs, nxt, obs)
        terminated = jnp.asarray(False)
        truncated = (k1 >= state.horizon) | failure
        done = terminated | truncated
        info = dict(
            failure=failure, ic1_violation=ic1, bad_action=bad, actuations=n_act, air_kg=air,
            tracking_error=e, **terms, solver_steps=n_steps, t=t1, x_ref=state.ref.value(t1), x_pst=x1,
            p_ch=y1[ip], valves_on=cmd.on, t_off=cmd.t_off, sigma=_f(0.0) if sigma is None else sigma,
            episode_return=nxt.ret, episode_length=k1, episode_actuations=nxt.n_act, episode_air_kg=nxt.air,
            episode_ic1=nxt.n_ic1, final_obs=obs, done=done,
            x_fine=jnp.where(failure, state.y[ix], y_fine[:, ix]),
        )  # fmt: skip
        return obs, nxt, r, terminated, truncated, info


def make_core(env_id_or_model: str, **kw) -> ClutchCore:
    """`ClutchCore` for ``"m0"``/``"m1"``/``"m2"`` or a registered id (``epcjax/ClutchM1-v0``)."""
    m = env_id_or_model.lower()
    for name in MODELS:
        if m.endswith(f"clutch{name}-v0") or m == name:
            if "action" not in kw:
                kw["action"] = "sigma" if name == "m2" else "duty"
            return ClutchCore(model=name, **kw)
    raise ValueError(f"unknown env {env_id_or_model!r}; use m0, m1, m2 or epcjax/ClutchM0-v0 ... M2-v0")

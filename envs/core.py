"""The functional core of the clutch environments: pure ``reset``/``step`` on pytrees.

The environment is the sampled-data closed loop of `epcjax.control.loop` with the agent in the
controller's seat (Fig. 5.1): every ``Ts`` = 5 ms the agent reads the measured outputs and the
reference and commands the valves; the plant is integrated over the interval by
`epcjax.control.loop.plant_step` (zero-order hold, the PWM switch-off instants as jump times)
on the metered plant (`Metered`: the mass through each valve, for the air cost R8).

* ``core = ClutchCore(model="m1", action="duty")``; ``params = core.default_params()``.
* ``obs, state = core.reset(key, params)``;
  ``obs, state, reward, terminated, truncated, info = core.step(key, state, action, params)``.
  Both are pure, jit and vmap (``jax.vmap(core.step, in_axes=(0, 0, 0, None))``); state and
  params are `equinox.Module` pytrees.
* **Auto-reset in the same step**: when an episode ends, ``step`` returns the first observation
  of the next episode (drawn from ``key``) and the state after reset; the transition that ended
  is kept whole in ``info``: ``info["final_obs"]`` (the last observation of the finished
  episode), ``info["done"]`` and ``reward``/``terminated``/``truncated`` of the finished step.
  Each env of a vmapped batch resets on its own.

Actions (``ClutchCore.action``):

* ``"sigma"`` (M2 only): a in [-1, 1], sigma_v = a sigma_max(p) for a >= 0 and |a| sigma_min(p)
  for a < 0, with the limits (2.28) at the measured p_ch, p_sup (Section 5.3.2).
* ``"duty"`` (M1, M0): duty cycles [sl, bl, se, be] in [0, 1]^4 of one PWM period T = Ts: each
  valve with a > 0 opens at the interval start and closes after t_s = a T (1 us resolution,
  Section 5.4.2). IC1 is enforced by **projection**: if a load and an exhaust duty are both > 0,
  the direction with the larger commanded flow area (a_s A_s + a_b A_b) is kept and the other
  set to 0; the violation is counted (``info["ic1_violation"]``, ``state.n_ic1``) and costs
  ``w_ic1``.
* ``"discrete"`` (M1, M0): an index 0..6 into the seven IC1-admissible combinations of Fig. 5.8
  (`epcjax.control.massflow.COMBINATIONS`), held for the whole interval.
* ``"flow"`` (M1, M0, an extra): a in [-1, 1] scaled like ``"sigma"`` to a demanded sigma_v,
  which the dynamic decomposition of the controller issue (`DynamicDecomposition`, Section
  5.4.2: PWM on-times from the valve characteristics (5.22); the packaged M0 measurement on M0,
  the ideal characteristic on M1) turns into valve commands: the agent is then the position
  controller of Fig. 5.1 and SMC3 drives the env through exactly this path. With
  ``EnvParams.pulse_fraction = f > 0`` the demand first passes a sigma-delta modulator
  (`epcjax.control.massflow.accumulate_pulses`, not in the thesis): the demanded mass
  accumulates in ``state.flow_debt`` [kg] and a pulse is commanded only once it exceeds
  ``f Ts max(sigma_max, |sigma_min|)``, then for the whole accumulated mass (fewer valve
  actuations for small and alternating demands; ``f = 0``, the default, is the plain path).
  ``state.prev_action`` (and so the observation) holds the modulated action, the one applied.
* ``"signed"`` (M1, M0, an extra): a in [-1, 1], the fraction of the full flow area of one
  direction (load for a > 0, exhaust for a < 0), small valve first: the small valve's duty
  covers |a| up to its share A_s/(A_s + A_b), the big valve the rest (the order of the dynamic
  decomposition, Section 5.4.2). IC1 holds by construction.

Out-of-range continuous actions are **clipped** to the action box (documented, not rejected:
Gaussian policies sample outside it); NaN actions are replaced by 0 (all valves closed) and
counted as ``info["bad_action"]``.

M1's valves are ideal: with ``pwm=True`` (default) a duty is an on/off pulse of length a T, as
on M0; with ``pwm=False`` the duty scales the flow over the whole interval (M1's proportional
valve, (3.12)-(3.13)), which is smooth in the action (the gradient-based training uses it).

Rewards (per step k -> k+1, weights in `EnvParams`):

    r = - w_track |e| (w_pos if e > 0 else 1)      e = (x_ref - x_pst)/X100 at t_{k+1}   (R2, R3)
        - w_act  n_act                               valve switch-on events in the interval   (R7)
        - w_air  m_air / 1 g                         air taken through the load valves       (R8)
        - w_ic1  [IC1 projected]

A positive error x_ref > x_pst is the piston below its reference, i.e. an overshoot in the
engagement direction (the s_k of Table 5.1), which R3 asks to attenuate most.

A solver failure (diffrax result != 0 or a non-finite state) ends the episode as truncated with
``info["failure"] = True``; the state is held at its last finite value, so no NaN leaves the
core.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray

import epcjax  # noqa: F401  (float64)
from epcjax.control.base import X100, flow_limits
from epcjax.control.loop import Metered, ValveCommand, plant_step, rest_state
from epcjax.control.massflow import COMBINATIONS
from epcjax.control.sequences import N_SEGMENTS, Reference, engagement_test, step_test
from epcjax.inputs import DutySchedule, MassFlowSchedule
from epcjax.models import make_model
from epcjax.params import IC2_BOX, Params, default_params, replace
from epcjax.smoothing import DEFAULT, Smoothing
from epcjax.solvers import SOLVERS, SolverConfig
from epcjax.solvers._waveform import split_interval

from . import references as refs

TS = 5e-3  # s: control interval = PWM period (Section 5.6.1, MODEL.md 8)
RESOLUTION = 1e-6  # s: on-time resolution (Section 5.4.2)
MODELS = ("m0", "m1", "m2")
ACTIONS = {"m2": ("sigma",), "m1": ("duty", "discrete", "signed", "flow"), "m0": ("duty", "discrete", "signed", "flow")}
REF_MODES = {"random": 0, "step": 1, "engagement": 2, "custom": 3}
# Table 2.7: sensor accuracy [% of range] x range -> the amplitude of uniform noise at noise = 1.
NOISE_AMPLITUDE = {"U_sup": 0.01 * 100.0, "i": 0.01 * 4.0, "p": 0.016 * 16e5, "x": 0.02 * 0.04}
P_REF = 1e5  # Pa: observation offset of the pressures
I_SCALE = 2.5  # A: observation scale of the valve currents
OBS_BOUND = 100.0  # every observation entry is clipped to [-OBS_BOUND, OBS_BOUND]


def _f(v):
    return jnp.asarray(v, dtype=float)


def _leaf(default):
    return eqx.field(converter=_f, default=default)


def _ileaf(default):
    return eqx.field(converter=lambda v: jnp.asarray(v, dtype=jnp.int32), default=default)


def fast_config(model: str) -> SolverConfig:
    """The env's default plant solve per control interval.

    M0 and M1: the Rosenbrock method Rodas5P of `epcjax.solve` (adaptive, one Jacobian per step;
    about 20x faster than Kvaerno5 + Newton on M0 at the same tolerance) where available, else
    Kvaerno5; rtol = atol = 1e-4 on M0 (the tolerance of the controller benchmark's M0 loops)
    and 1e-6 on M1. M2: Tsit5, 1e-8 (as `epcjax.control.loop.default_config`).
    """
    if model == "m2":
        return SolverConfig(solver="tsit5", rtol=1e-8, atol=1e-8, dt0=1e-4, max_steps=4096)
    solver = "rodas5p" if "rodas5p" in SOLVERS else "kvaerno5"
    tol = 1e-4 if model == "m0" else 1e-6
    return SolverConfig(solver=solver, rtol=tol, atol=tol, dt0=1e-6, max_steps=16384)


class EnvParams(eqx.Module):
    """Everything an episode may vary, as leaves (no recompilation when they change).

    Attributes:
        plant: nominal plant parameters (`epcjax.params.Params`, MODEL.md defaults of the model).
        smoothing: the plant's switch widths (`epcjax.smoothing.Smoothing`, smooth mode).
        config: the per-interval `SolverConfig` (`fast_config`).
        w_track: weight of the tracking error |e|/X100 per step [-].
        w_pos: extra factor on positive errors x_ref > x_pst (R3) [-].
        w_act: cost per valve actuation (R7) [-].
        w_air: cost per gram of air through the load valves (R8) [1/g].
        w_ic1: cost per IC1 projection [-].
        max_steps: episode length in control intervals (5 ms each) [-].
        ref_mode: 0 random family, 1 step test, 2 engagement test, 3 ``custom_ref``.
        custom_ref: the reference of ref_mode 3 (a `Reference` with `N_SEGMENTS` segments).
        noise: factor on the Table 2.7 sensor accuracies (uniform noise; 0 = exact) [-].
        randomize: domain-randomisation strength in [0, 1]: each episode draws
            V_d, Fl_scale, mu_pst (relative boxes ``rel_box``) and the IC2 disturbances
            (``IC2_BOX``) uniformly and moves ``randomize`` of the way from nominal [-].
        rel_box: (3, 2) relative ranges of [V_d, Fl_scale, mu_pst] [-].
        x0_jitter: random offset of the initial rest stroke in the random family [m].
        length_jitter: the random family's episodes last max_steps - U{0..length_jitter}
            intervals (decorrelates the resets of a vectorised batch) [-].
        pulse_fraction: ``"flow"`` action only: the sigma-delta modulator's pulse threshold as a
            fraction of the larger flow limit's mass per interval, in [0, 1]; 0 = off [-].
    """

    plant: Params
    smoothing: Smoothing = DEFAULT
    config: SolverConfig = eqx.field(default_factory=lambda: fast_config("m1"))
    w_track: Float[Array, ""] = _leaf(1.0)
    w_pos: Float[Array, ""] = _leaf(3.0)
    w_act: Float[Array, ""] = _leaf(0.02)
    w_air: Float[Array, ""] = _leaf(1.0)
    w_ic1: Float[Array, ""] = _leaf(0.1)
    max_steps: Int[Array, ""] = _ileaf(300)
    ref_mode: Int[Array, ""] = _ileaf(0)
    custom_ref: Reference = eqx.field(default_factory=step_test)
    noise: Float[Array, ""] = _leaf(0.0)
    randomize: Float[Array, ""] = _leaf(0.0)
    rel_box: Float[Array, "3 2"] = _leaf(((0.8, 1.2), (0.9, 1.1), (0.7, 1.3)))
    x0_jitter: Float[Array, ""] = _leaf(0.0)
    length_jitter: Int[Array, ""] = _ileaf(0)
    pulse_fraction: Float[Array, ""] = _leaf(0.0)

    def __check_init__(self):
        self.validate()

    def validate(self) -> "EnvParams":
        """Raise ValueError on out-of-range concrete fields (traced ones are skipped); returns self."""
        from epcjax.validation import is_concrete

        def concrete(name):
            return is_concrete(getattr(self, name))

        for name in ("w_track", "w_pos", "w_act", "w_air", "w_ic1", "noise", "x0_jitter"):
            if not concrete(name):
                continue
            v = np.asarray(getattr(self, name))
            if not np.all(np.isfinite(v) & (v >= 0)):
                unit = " m" if name == "x0_jitter" else ""
                raise ValueError(f"EnvParams.{name} must be finite and >= 0{unit}, got {v}")
        for name in ("randomize", "pulse_fraction"):
            if concrete(name):
                r = np.asarray(getattr(self, name))
                if not np.all((r >= 0) & (r <= 1)):
                    raise ValueError(f"EnvParams.{name} must lie in [0, 1], got {r}")
        if concrete("max_steps") and not np.all(np.asarray(self.max_steps) >= 1):
            raise ValueError(f"EnvParams.max_steps must be >= 1, got {np.asarray(self.max_steps)}")
        if concrete("ref_mode") and not np.all(np.isin(np.asarray(self.ref_mode), list(REF_MODES.values()))):
            raise ValueError(f"EnvParams.ref_mode must be one of {REF_MODES}, got {np.asarray(self.ref_mode)}")
        if concrete("length_jitter") and not np.all(np.asarray(self.length_jitter) >= 0):
            raise ValueError(f"EnvParams.length_jitter must be an integer >= 0, got {np.asarray(self.length_jitter)}")
        if concrete("rel_box"):
            b = np.asarray(self.rel_box, dtype=float)
            if b.ndim < 2 or b.shape[-2:] != (3, 2):
                raise ValueError(f"EnvParams.rel_box must have shape (3, 2) ([V_d, Fl_scale, mu_pst] x [lo, hi]), "
                                 f"got shape {b.shape}")  # fmt: skip
            lo, hi = b[..., 0], b[..., 1]
            if not (np.all(np.isfinite(b)) and np.all((lo > 0) & (lo <= hi))):
                raise ValueError(f"EnvParams.rel_box rows [lo, hi] must be finite with 0 < lo <= hi, got {b.tolist()}")
        if self.smoothing.hard:
            raise ValueError("EnvParams.smoothing must be smooth (the hard M0 solver is host-side, not jittable)")
        return self

    @property
    def max_steps_in_episode(self):
        """gymnax's name of ``max_steps`` (rejax's evaluation reads it)."""
        return self.max_steps

    def replace(self, **kw) -> "EnvParams":
        """A copy with fields replaced (``ref_mode`` also as a name: "step", "engagement", ...)."""
        if isinstance(kw.get("ref_mode"), str):
            name = kw["ref_mode"]
            if name not in REF_MODES:
                raise ValueError(f"ref_mode must be one of {tuple(REF_MODES)}, got {name!r}")
            kw["ref_mode"] = REF_MODES[name]
        names = list(kw)
        out = eqx.tree_at(lambda p: [getattr(p, n) for n in names], self,
                          [_convert(n, kw[n]) for n in names], is_leaf=lambda x: x is None)  # fmt: skip
        return out.validate()


def _convert(name, v):
    if name in ("max_steps", "ref_mode", "length_jitter"):
        return jnp.asarray(v, dtype=jnp.int32)
    if isinstance(v, (int, float, np.ndarray, list, tuple)) and name not in ("plant", "smoothing", "config", "custom_ref"):
        return jnp.asarray(v, dtype=float)
    return v


class EnvState(eqx.Module):
    """The carry of one environment.

    Attributes:
        k: control interval index (t_k = k Ts) [-].
        y: metered plant state (model states + 4 cumulative valve masses [kg]).
        plant: this episode's plant parameters (randomised at reset).
        ref: this episode's reference.
        x_prev: previous measured stroke [m] (for the velocity proxy of the observation).
        prev_action: last applied (clipped, projected) action in the env's action encoding.
        on, t_off: the previous interval's valve command (actuation counting, R7).
        ret: return so far; n_act: actuations so far; air: air so far [kg]; n_ic1: IC1
            projections so far; failed: a solver failure ended the episode.
        obs: the current observation.
        meas: the current measurement [x_pst m, p_ch Pa, p_sup Pa, U_sup V] (float64).
        horizon: this episode's length in intervals (max_steps minus the length jitter).
        flow_debt: the sigma-delta modulator's demanded but not yet commanded mass [kg]
            (``"flow"`` action with ``pulse_fraction > 0``; else 0).
    """

    k: Int[Array, ""]
    y: Float[Array, " n"]
    plant: Params
    ref: Reference
    x_prev: Float[Array, ""]
    prev_action: Float[Array, " a"]
    on: Float[Array, "4"]
    t_off: Float[Array, "4"]
    ret: Float[Array, ""]
    n_act: Int[Array, ""]
    air: Float[Array, ""]
    n_ic1: Int[Array, ""]
    failed: Array
    obs: Float[Array, " o"]
    meas: Float[Array, "4"]
    horizon: Int[Array, ""]
    flow_debt: Float[Array, ""]


class ClutchCore(eqx.Module):
    """The static description of a clutch environment (all fields static: one compile each).

    Attributes:
        model: ``"m0"``, ``"m1"`` or ``"m2"``.
        action: see the module docstring (`ACTIONS` lists what each model accepts).
        pwm: M1 only: duties as on/off pulses (True) or as proportional flow (False).
        n_preview: reference samples in the observation (current one included) [-].
        preview_stride: spacing of the preview samples in control intervals [-].
        currents: append the four valve currents to the observation (M0; zeros otherwise).
        integrator: ``"auto"`` (the default: ``"rk4"`` on M2, ``"split"`` on M0, ``"adaptive"``
            on M1), ``"adaptive"`` (`plant_step`: Tsit5 at 1e-8 on M2, Rodas5P on M1/M0),
            ``"split"`` (M0 only: `epcjax.solvers._waveform.split_interval`, the valve blocks integrated
            apart from the chamber/piston block with ``params.config``'s solver and tolerances;
            over 40-step rollouts more accurate in x_pst (12x max, 7x RMS error) than the
            monolithic solve at the same 1e-4, and 3.4x faster at batch 1024;
            ``info["solver_steps"]`` is then the chamber block's steps plus the most any valve
            block took; docs/performance.md "The split scheme in the env") or ``"rk4"`` (M2
            only: fixed-step classical RK4 with ``rk4_substeps`` per interval and the input held
            at its value at the interval's start; against the adaptive solve on 64 x 300 random
            actions: max |x_pst error| 7e-8 m (6.9e-6 of X100 = 10 mm), |p_ch error| 0.9 Pa, return
            1.3e-5 of 266, at 35x the env steps/s of the bare transition at batch 64; docs/rl.md).
            The resolved value is `ClutchCore.integrator_kind`.
        rk4_substeps: RK4 steps per 5 ms interval [-].
        n_sub: plant samples per interval in ``info["x_fine"]`` (t_k + i Ts/n_sub, i < n_sub;
            the evaluation uses 5, i.e. the 1 ms grid of the controller benchmark) [-].
    """

    model: str = eqx.field(static=True, default="m1")
    action: str = eqx.field(static=True, default="duty")
    pwm: bool = eqx.field(static=True, default=True)
    n_preview: int = eqx.field(static=True, default=5)
    preview_stride: int = eqx.field(static=True, default=4)
    currents: bool = eqx.field(static=True, default=False)
    integrator: str = eqx.field(static=True, default="auto")
    rk4_substeps: int = eqx.field(static=True, default=5)
    n_sub: int = eqx.field(static=True, default=1)

    def __check_init__(self):
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {self.model!r}")
        if self.action not in ACTIONS[self.model]:
            raise ValueError(f"action {self.action!r} is not available on {self.model.upper()}; "
                             f"allowed: {ACTIONS[self.model]}")  # fmt: skip
        if self.n_preview < 1 or self.preview_stride < 1:
            raise ValueError(f"n_preview and preview_stride must be >= 1, got {self.n_preview}, {self.preview_stride}")
        if self.integrator not in ("auto", "adaptive", "rk4", "split"):
            raise ValueError(f"integrator must be 'auto', 'adaptive', 'rk4' or 'split', got {self.integrator!r}")
        if self.integrator == "rk4" and self.model != "m2":
            raise ValueError(f"integrator='rk4' is for the non-stiff M2 only (M0/M1 are stiff), got model {self.model!r}")
        if self.integrator == "split" and self.model != "m0":
            raise ValueError(f"integrator='split' splits M0's valve blocks off and is for M0 only, got model {self.model!r}")
        if self.n_sub < 1:
            raise ValueError(f"n_sub must be >= 1, got {self.n_sub}")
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
        """Continuous action size (1 for sigma/signed, 4 for duty); discrete: 7 choices."""
        return {"sigma": 1, "signed": 1, "flow": 1, "duty": 4, "discrete": 1}[self.action]

    @property
    def n_discrete(self) -> int:
        return len(COMBINATIONS)

    @property
    def action_low(self) -> np.ndarray:
        return np.full(self.action_dim, 0.0 if self.action == "duty" else -1.0)

    @property
    def action_high(self) -> np.ndarray:
        return np.ones(self.action_dim)

    @property
    def obs_dim(self) -> int:
        return 5 + self.n_preview + 1 + self._prev_dim + (4 if self.currents else 0)

    @property
    def _prev_dim(self) -> int:
        return 4 if self.action in ("duty", "discrete") else 1

    def obs_names(self) -> tuple[str, ...]:
        names = ["x_meas", "dx_meas", "p_ch", "p_sup", "U_sup"]
        names += [f"ref_{j * self.preview_stride}" for j in range(self.n_preview)] + ["error"]
        names += [f"prev_{v}" for v in (("sl", "bl", "se", "be") if self._prev_dim == 4 else ("a",))]
        if self.currents:
            names += ["i_sl", "i_bl", "i_se", "i_be"]
        return tuple(names)

    def default_params(self, **kw) -> EnvParams:
        """`EnvParams` with MODEL.md's plant for this model and `fast_config`; ``kw`` override."""
        p = EnvParams(plant=default_params(self.model), config=fast_config(self.model))
        return p.replace(**kw) if kw else p

    def plant_model(self, plant: Params, smoothing: Smoothing = DEFAULT):
        return make_model(self.model, params=plant, smoothing=smoothing)

    # --- reset ----------------------------------------------------------------------------

    def sample_plant(self, key: PRNGKeyArray, params: EnvParams) -> Params:
        """Domain randomisation: V_d, Fl_scale, mu_pst (relative) and the IC2 disturbances."""
        k1, k2 = jax.random.split(key)
        nom = params.plant
        u = jax.random.uniform(k1, (3,))
        rel = params.rel_box[:, 0] + u * (params.rel_box[:, 1] - params.rel_box[:, 0])
        rel = 1.0 + params.randomize * (rel - 1.0)
        lo = jnp.array([b[0] for b in IC2_BOX.values()])
        hi = jnp.array([b[1] for b in IC2_BOX.values()])
        d_nom = nom.disturbances.as_vector()
        d = lo + jax.random.uniform(k2, (5,)) * (hi - lo)
        d = d_nom + params.randomize * (d - d_nom)
        vals = dict(V_d=nom.chamber.V_d * rel[0], Fl_scale=nom.load.scale * rel[1], mu_pst=nom.piston.mu_pst * rel[2])
        vals.update({name: d[j] for j, name in enumerate(IC2_BOX)})
        return replace(nom, **vals)

    def sample_reference(self, key: PRNGKeyArray, params: EnvParams) -> Reference:
        horizon = params.max_steps.astype(float) * TS
        rnd = refs.random_reference(key, horizon)
        mode = params.ref_mode
        cands = (rnd, step_test(), engagement_test(), params.custom_ref)
        out = cands[0]
        for j in range(1, 4):
            out = jax.tree_util.tree_map(lambda a, b, j=j: jnp.where(mode == j, b, a), out, cands[j])
        return out

    def reset(self, key: PRNGKeyArray, params: EnvParams):
        """``(obs, state)``: the plant at rest at the reference's initial stroke (pure)."""
        k_plant, k_ref, k_x0, k_noise, k_len = jax.random.split(key, 5)
        plant_p = self.sample_plant(k_plant, params)
        ref = self.sample_reference(k_ref, params)
        x0 = ref.value(0.0)
        jit = params.x0_jitter * jax.random.uniform(k_x0, (), minval=-1.0, maxval=1.0)
        x0 = jnp.where(params.ref_mode == 0, jnp.clip(x0 + jit, 0.0, X100), x0)
        plant = self.plant_model(plant_p, params.smoothing)
        y = jnp.concatenate([rest_state(plant, x0), jnp.zeros(4)])
        meas = self._measure(plant, y, k_noise, params)
        z4 = jnp.zeros(4)
        jl = jax.random.randint(k_len, (), 0, jnp.maximum(params.length_jitter, 0) + 1)  # validate: >= 0
        horizon = jnp.where(params.ref_mode == 0, jnp.maximum(params.max_steps - jl, 1), params.max_steps)
        state = EnvState(
            k=jnp.asarray(0, jnp.int32), y=y, plant=plant_p, ref=ref, x_prev=meas["x"],
            prev_action=jnp.zeros(self._prev_dim), on=z4, t_off=z4, ret=_f(0.0),
            n_act=jnp.asarray(0, jnp.int32), air=_f(0.0), n_ic1=jnp.asarray(0, jnp.int32),
            failed=jnp.asarray(False), obs=jnp.zeros(self.obs_dim, jnp.float32), meas=_meas_vec(meas),
            horizon=horizon.astype(jnp.int32), flow_debt=_f(0.0),
        )  # fmt: skip
        obs = self._observe(state, meas, params)
        return obs, eqx.tree_at(lambda s: s.obs, state, obs)

    # --- measurement and observation ------------------------------------------------------

    def _measure(self, plant, y, key, params: EnvParams) -> dict:
        """Measured outputs (2.69)-(2.71) with uniform noise of ``noise`` x Table 2.7."""
        names = plant.state_names
        d = plant.params.disturbances
        u = jax.random.uniform(key, (7,), minval=-1.0, maxval=1.0) * params.noise
        x = y[names.index("x_pst")] + u[0] * NOISE_AMPLITUDE["x"]
        p = y[names.index("p_ch")] + u[1] * NOISE_AMPLITUDE["p"]
        U = d.U_sup + u[2] * NOISE_AMPLITUDE["U_sup"]
        if plant.name == "m0":
            i = y[jnp.array([0, 3, 6, 9])] + u[3:7] * NOISE_AMPLITUDE["i"]
        else:
            i = jnp.zeros(4)
        return dict(x=x, p=p, U=U, p_sup=d.p_sup, i=i)

    def _observe(self, state: EnvState, meas: dict, params: EnvParams) -> Float[Array, " o"]:
        t = state.k.astype(float) * TS
        tp = t + TS * self.preview_stride * jnp.arange(self.n_preview)
        r = state.ref.value(tp) / X100
        x = meas["x"] / X100
        parts = [
            jnp.stack([x, 10.0 * (meas["x"] - state.x_prev) / X100, (meas["p"] - P_REF) / 5e5,
                       (meas["p_sup"] - 9.5e5) / 2.5e5, (meas["U"] - 24.0) / 8.0]),
            r, jnp.stack([r[0] - x]), state.prev_action,
        ]  # fmt: skip
        if self.currents:
            parts.append(meas["i"] / I_SCALE)
        obs = jnp.clip(jnp.nan_to_num(jnp.concatenate(parts), nan=0.0), -OBS_BOUND, OBS_BOUND)
        return obs.astype(jnp.float32)

    # --- actions --------------------------------------------------------------------------

    def decode_action(self, action, meas: dict, plant_p: Params):
        """Action -> (sigma_v [kg/s] or None, valve command, duties (4,) unrounded, applied action
        (``prev_action`` encoding), IC1 projected?, bad action?)."""
        A_s, A_b = plant_p.small.A_eff, plant_p.big.A_eff
        no = jnp.asarray(False)
        if self.action == "discrete":
            a = jnp.asarray(action).reshape(())
            bad = ~((a >= 0) & (a < self.n_discrete))
            j = jnp.clip(jnp.round(a), 0, self.n_discrete - 1).astype(jnp.int32)
            on = jnp.asarray(COMBINATIONS)[j]
            return None, ValveCommand(on=on, t_off=on * TS), on, on, no, bad
        a = jnp.asarray(action, dtype=float).reshape(self.action_dim)
        bad = jnp.any(~jnp.isfinite(a))
        a = jnp.where(jnp.isfinite(a), a, 0.0)
        a = jnp.clip(a, self.action_low, self.action_high)
        if self.action in ("sigma", "flow"):
            sigma, _, _ = _flow_of_action(a[0], meas)
            if self.action == "sigma":
                return sigma, ValveCommand.closed(), jnp.zeros(4), a, no, bad
            if self.model == "m1" and not self.pwm:
                duty = flow_to_duty(sigma, meas["p"], meas["p_sup"])
                return sigma, _command(duty), duty, a, no, bad
            cmd = self._allocator().command(sigma, _measurement(meas), TS)
            return sigma, cmd, cmd.duty(TS), a, no, bad
        if self.action == "signed":
            duty = signed_to_duty(a[0], A_s, A_b)
            ic1 = no
        else:
            load = a[0] * A_s + a[1] * A_b
            exh = a[2] * A_s + a[3] * A_b
            # IC1 is decided on the duties, not on the flow areas: a tiny duty times an area of
            # ~1e-6 m^2 underflows to a subnormal, which XLA flushes to zero (found by hypothesis:
            # a load duty of 2.2e-308 next to a full exhaust duty passed unprojected)
            ic1 = jnp.any(a[:2] > 0) & jnp.any(a[2:] > 0)
            keep_load = load >= exh
            duty = jnp.where(ic1, jnp.where(keep_load, a * jnp.array([1.0, 1, 0, 0]), a * jnp.array([0.0, 0, 1, 1])), a)
        applied = duty if self.action == "duty" else a
        return None, _command(duty), duty, applied, ic1, bad

    def _modulate(self, action, meas: dict, debt, params: EnvParams):
        """``(action, flow_debt)`` after the sigma-delta modulator of the ``"flow"`` action
        (`epcjax.control.massflow.accumulate_pulses`, threshold ``params.pulse_fraction``).

        The original action passes through unchanged where the modulator is off
        (``pulse_fraction = 0``: bitwise the plain path) or the action is not finite (so that
        `decode_action` still zeroes and counts it); other actions are not modulated.
        """
        if self.action != "flow" or self.model == "m2":
            return action, debt
        from epcjax.control.massflow import accumulate_pulses

        a = jnp.asarray(action, dtype=float).reshape(1)
        ok = jnp.all(jnp.isfinite(a))
        a0 = jnp.clip(jnp.where(ok, a[0], 0.0), -1.0, 1.0)
        sigma, lo, hi = _flow_of_action(a0, meas)
        sigma_cmd, debt_new = accumulate_pulses(sigma, debt, lo, hi, params.pulse_fraction, TS)
        a_cmd = action_of_flow(sigma_cmd, lo, hi)
        on = (params.pulse_fraction > 0) & ok
        return jnp.where(on, a_cmd[None], a), jnp.where(on, debt_new, debt)

    def _allocator(self):
        """The dynamic decomposition (Section 5.4.2) of the ``"flow"`` action: the packaged M0
        valve characteristics on M0, the ideal ones (t_s/T = sigma_T/sigma_m) on M1."""
        from epcjax.control.massflow import DynamicDecomposition, ideal_lut, load_lut

        return DynamicDecomposition(lut=load_lut() if self.model == "m0" else ideal_lut())

    def _inputs(self, sigma, cmd: ValveCommand, duty, t0):
        if self.model == "m2":
            return MassFlowSchedule.constant(sigma)
        if self.model == "m1" and not self.pwm:
            return DutySchedule.constant(duty, allow_ic1=True)
        return cmd.to_schedule(t0, TS)

    # --- step -----------------------------------------------------------------------------

    def _advance(self, metered: Metered, inputs, cmd: ValveCommand, y, t0, params: EnvParams):
        if self.integrator_kind == "split":
            y1, fine = split_interval(metered.inner, cmd.on, cmd.t_off, y, TS, config=params.config,
                                      n_sub=self.n_sub, meters=True)  # fmt: skip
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

    def step(self, key: PRNGKeyArray, state: EnvState, action, params: EnvParams):
        """One control interval, then auto-reset if the episode ended (pure).

        Returns ``(obs, state, reward, terminated, truncated, info)``.
        """
        k_step, k_reset = jax.random.split(key)
        obs, nxt, reward, terminated, truncated, info = self.transition(k_step, state, action, params)
        done = info["done"]
        obs_r, state_r = self.reset(k_reset, params)
        state_out = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), state_r, nxt)
        obs_out = jnp.where(done, obs_r, obs)
        return obs_out, state_out, reward, terminated, truncated, info

    def transition(self, key: PRNGKeyArray, state: EnvState, action, params: EnvParams):
        """One control interval without the auto-reset (pure; what BPTT differentiates).

        Returns ``(obs, state, reward, terminated, truncated, info)`` of the interval.
        """
        k_noise = key
        plant = self.plant_model(state.plant, params.smoothing)
        metered = Metered(plant)
        n = plant.n_states
        t0 = state.k.astype(float) * TS
        meas_now = dict(x=state.meas[0], p=state.meas[1], p_sup=state.meas[2], U=state.meas[3])
        action, debt = self._modulate(action, meas_now, state.flow_debt, params)
        sigma, cmd, duty, applied, ic1, bad = self.decode_action(action, meas_now, state.plant)
        inputs = self._inputs(sigma, cmd, duty, t0)
        y1, code, n_steps, y_fine = self._advance(metered, inputs, cmd, state.y, t0, params)
        failure = (code != 0) | ~jnp.all(jnp.isfinite(y1))
        y1 = jnp.where(failure, state.y, y1)
        # costs
        t1 = t0 + TS
        x1 = y1[plant.state_names.index("x_pst")]
        e = (state.ref.value(t1) - x1) / X100
        e = jnp.clip(e, -2.0, 2.0)
        track = params.w_track * jnp.abs(e) * jnp.where(e > 0, params.w_pos, 1.0)
        open_at_end = (state.on > 0.5) & (state.t_off >= TS - 1e-12)
        n_act = jnp.sum((cmd.on > 0.5) & ~open_at_end).astype(jnp.int32)
        dm = y1[n:] - state.y[n:]
        air = jnp.maximum(dm[0] + dm[1], 0.0)
        reward = -(track + params.w_act * n_act + params.w_air * 1e3 * air + params.w_ic1 * ic1)
        reward = jnp.nan_to_num(reward, nan=-10.0, posinf=-10.0, neginf=-10.0)
        # next observation
        k1 = state.k + 1
        meas = self._measure(plant, y1, k_noise, params)
        nxt = EnvState(
            k=k1, y=y1, plant=state.plant, ref=state.ref, x_prev=meas_now["x"], prev_action=applied,
            on=cmd.on, t_off=cmd.t_off, ret=state.ret + reward, n_act=state.n_act + n_act,
            air=state.air + air, n_ic1=state.n_ic1 + ic1.astype(jnp.int32), failed=failure, obs=state.obs,
            meas=_meas_vec(meas), horizon=state.horizon, flow_debt=debt,
        )  # fmt: skip
        obs = self._observe(nxt, meas, params)
        nxt = eqx.tree_at(lambda s: s.obs, nxt, obs)
        terminated = jnp.asarray(False)
        truncated = (k1 >= state.horizon) | failure
        done = terminated | truncated
        info = dict(
            failure=failure, ic1_violation=ic1, bad_action=bad, actuations=n_act, air_kg=air,
            tracking_error=e, reward_track=-track, reward_act=-params.w_act * n_act,
            reward_air=-params.w_air * 1e3 * air, reward_ic1=-params.w_ic1 * ic1,
            solver_steps=n_steps, t=t1, x_ref=state.ref.value(t1), x_pst=x1,
            p_ch=y1[plant.state_names.index("p_ch")], valves_on=cmd.on, t_off=cmd.t_off, sigma=_f(0.0) if sigma is None else sigma,
            episode_return=nxt.ret, episode_length=k1, episode_actuations=nxt.n_act, episode_air_kg=nxt.air,
            episode_ic1=nxt.n_ic1, final_obs=obs, done=done,
            x_fine=jnp.where(failure, state.y[plant.state_names.index("x_pst")],
                             y_fine[:, plant.state_names.index("x_pst")]),
        )  # fmt: skip
        return obs, nxt, reward, terminated, truncated, info


def _flow_of_action(a, meas: dict):
    """(sigma_v [kg/s], sigma_min, sigma_max) of a ``"sigma"``/``"flow"`` action a in [-1, 1]:
    a sigma_max(p) for a >= 0, |a| sigma_min(p) below, with the limits (2.28) at the measured
    p_ch, p_sup (Section 5.3.2)."""
    lo, hi = flow_limits(make_model("m2"), meas["p"], meas["p_sup"])
    return jnp.where(a >= 0, a * hi, -a * lo), lo, hi


def action_of_flow(sigma, sigma_min, sigma_max):
    """The ``"sigma"``/``"flow"`` action that decodes to sigma_v [kg/s] (the inverse of
    `_flow_of_action`): sigma / sigma_max for sigma >= 0, sigma / |sigma_min| below.

    The denominator is selected before dividing: at p_ch = p_amb the exhaust limit sigma_min is
    0, and a division in an unselected branch (0/0) would put NaN into gradients through here."""
    return sigma / jnp.maximum(jnp.where(sigma >= 0, sigma_max, -sigma_min), 1e-12)


def _command(duty) -> ValveCommand:
    """PWM command of duties [sl, bl, se, be]: open at the interval start, closed after the
    on-time duty T rounded to the 1 us resolution (Section 5.4.2)."""
    t_off = jnp.round(duty * TS / RESOLUTION) * RESOLUTION
    return ValveCommand(on=(t_off > 0).astype(float), t_off=t_off)


def _measurement(meas: dict):
    from epcjax.control.base import Measurement

    return Measurement(t=jnp.zeros(()), x_pst=meas["x"], p_ch=meas["p"], U_sup=meas["U"], p_sup=meas["p_sup"])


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
    pair = jnp.stack([d_s, d_b])
    z = jnp.zeros(2)
    return jnp.where(load, jnp.concatenate([pair, z]), jnp.concatenate([z, pair]))


def _meas_vec(meas: dict) -> Float[Array, "4"]:
    return jnp.stack([meas["x"], meas["p"], meas["p_sup"], meas["U"]])


def signed_to_duty(a, A_s, A_b) -> Float[Array, "4"]:
    """The ``"signed"`` action a in [-1, 1] -> duties [sl, bl, se, be]: |a| is the fraction of
    the direction's full flow area A_s + A_b, the small valve first (Section 5.4.2's order)."""
    f = jnp.abs(a) * (A_s + A_b)
    d_s = jnp.clip(f / A_s, 0.0, 1.0)
    d_b = jnp.clip((f - A_s) / A_b, 0.0, 1.0)
    pair = jnp.stack([d_s, d_b])
    z = jnp.zeros(2)
    return jnp.where(a >= 0, jnp.concatenate([pair, z]), jnp.concatenate([z, pair]))


def rk4_interval(metered: Metered, inputs, y, t0, Ts, n: int, save: bool = True):
    """Classical RK4 with ``n`` equal steps over [t0, t0 + Ts] under a held input (M2 only:
    its eigenvalues are ~300 rad/s, h lambda = 0.3 at n = 5). Returns (y1, result_code, n, ys),
    ys (n, n_y) the states after each step (``save``; else None)."""
    h = Ts / n
    u = inputs(t0, y, metered)

    def f(yy):
        return metered.vector_field(t0, yy, u)

    def body(yy, _):
        k1 = f(yy)
        k2 = f(yy + 0.5 * h * k1)
        k3 = f(yy + 0.5 * h * k2)
        k4 = f(yy + h * k3)
        y_next = yy + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return y_next, (y_next if save else None)

    y1, ys = jax.lax.scan(body, y, None, length=n)
    return y1, jnp.asarray(0, jnp.int32), jnp.asarray(n, jnp.int32), ys


def make_core(env_id_or_model: str, **kw) -> ClutchCore:
    """`ClutchCore` for ``"m0"``/``"m1"``/``"m2"`` or a registered id (``epcjax/ClutchM1-v0``)."""
    m = env_id_or_model.lower()
    for name in MODELS:
        if m.endswith(f"clutch{name}-v0") or m == name:
            if "action" not in kw:
                kw["action"] = "sigma" if name == "m2" else "duty"
            return ClutchCore(model=name, **kw)
    raise ValueError(f"unknown env {env_id_or_model!r}; use m0, m1, m2 or epcjax/ClutchM0-v0 ... M2-v0")


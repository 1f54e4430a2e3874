"""The env's timing, its per-episode parameters (`EnvParams`) and its carry (`EnvState`).

Both are `equinox.Module` pytrees whose fields are leaves: changing one does not recompile.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

import epcjax  # noqa: F401  (float64)
from epcjax.control.sequences import Reference, step_test
from epcjax.params import Params
from epcjax.smoothing import DEFAULT, Smoothing
from epcjax.solvers import SolverConfig, interval_config

TS = 5e-3  # s: control interval = PWM period (Section 5.6.1, MODEL.md 8)
RESOLUTION = 1e-6  # s: on-time resolution (Section 5.4.2)
MODELS = ("m0", "m1", "m2")
REF_MODES = {"random": 0, "step": 1, "engagement": 2, "custom": 3}
# rtol = atol of the per-interval solve: M0 at the controller benchmark's M0 loops' 1e-4, M2 as
# `epcjax.control.loop.default_config`
_TOLERANCE = {"m0": 1e-4, "m1": 1e-6, "m2": 1e-8}


def fast_config(model: str) -> SolverConfig:
    """The env's default plant solve per control interval (`epcjax.solvers.interval_config`).

    M0 and M1 (stiff): Rodas5P at rtol = atol = 1e-4 on M0 and 1e-6 on M1; M2 (non-stiff): Tsit5
    at 1e-8.
    """
    return interval_config(stiff=model != "m2", tol=_TOLERANCE[model])


def _f(v):
    return jnp.asarray(v, dtype=float)


def _leaf(default):
    return eqx.field(converter=_f, default=default)


def _ileaf(default):
    return eqx.field(converter=lambda v: jnp.asarray(v, dtype=jnp.int32), default=default)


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
        w_band: cost per unit of `envs.rewards.band_excess` (|e| beyond 4 % of X100 once the
            reference has settled for 0.3 s: the Section 5.6 band) per step [-]; 0 = off.
        w_over: cost per %^2 of the largest overshoot of each reference segment entered
            downwards (`envs.rewards.overshoot`: the s_k of Table 5.1), charged as it grows
            [1/%^2]; 0 = off.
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
    w_band: Float[Array, ""] = _leaf(0.0)
    w_over: Float[Array, ""] = _leaf(0.0)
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

        for name in ("w_track", "w_pos", "w_act", "w_air", "w_ic1", "w_band", "w_over", "noise", "x0_jitter"):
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
        prev_action: last applied (clipped, projected) action in the coding's applied encoding
            (`envs.actions.ActionCoding.applied_names`).
        on, t_off: the previous interval's valve command (actuation counting, R7).
        ret: return so far; n_act: actuations so far; air: air so far [kg]; n_ic1: IC1
            projections so far; failed: a solver failure ended the episode.
        obs: the current observation.
        meas: the current measurement [x_pst m, p_ch Pa, p_sup Pa, U_sup V] (float64).
        horizon: this episode's length in intervals (max_steps minus the length jitter).
        flow_debt: the sigma-delta modulator's demanded but not yet commanded mass [kg]
            (``"flow"`` action with ``pulse_fraction > 0``; else 0).
        e_lowpass: the measured tracking error (x_ref - x_meas)/X100, low-passed with the core's
            ``error_lowpass`` time constant (`envs.observations.lowpass_error`; 0 without one).
        overshoot_peak: the largest overshoot of the reference's current segment so far
            (`envs.rewards.overshoot_peak`) [-], for the ``w_over`` term.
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
    e_lowpass: Float[Array, ""]
    overshoot_peak: Float[Array, ""]

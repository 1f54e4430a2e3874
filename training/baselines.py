"""The SMC baselines as env policies: the SMC (5.16)-(5.19) of `epcjax.control.smc` through the
env's ``"flow"`` (M1/M0: dynamic decomposition, Section 5.4.2) or ``"sigma"`` (M2) action.

* `SMCPolicy` (SMC3, SMC) reads the plant's own [x, v, a] and p_ch (full-state feedback, as
  Table 5.1's SIL tests and `epcjax.control.loop.TrueState`), i.e. the env *state*, not the
  observation: a privileged baseline.
* `ObserverSMCPolicy` (SMC4) reads only what the sensors give (the env's measured stroke,
  chamber and supply pressures, with the env's sensor noise): [x, v, a] come from the high-gain
  observer of Section 5.5 (`epcjax.control.observer.HighGainObserver`), which it carries from
  step to step (``init_memory`` / ``act``). No privileged state.

The SMC's sigma_v is encoded as the env action a = sigma/sigma_max (sigma >= 0) or
sigma/|sigma_min| (sigma < 0), which the env decodes to the same sigma_v, so the valve commands
are those of `epcjax.control.benchmark.make_loop("SMC3")` / ``("SMC4")`` (M0) / ``("SMC")``
(M2).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from envs.core import TS, ClutchCore, EnvParams, EnvState, action_of_flow
from epcjax.smoothing import DEFAULT, Smoothing

from .evaluate import MemoryPolicy


class SMCPolicy(eqx.Module):
    """``policy(key, obs, state) -> action``: the SMC `SlidingMode` ``ctrl`` on the true state
    of ``core``'s plant, encoded as a ``"flow"``/``"sigma"`` action."""

    core: ClutchCore
    ctrl: eqx.Module
    smoothing: Smoothing = DEFAULT

    def __call__(self, key, obs, state: EnvState, shift=None):
        """The action; ``shift(x_ref) -> dx`` [m], if given, offsets the reference the SMC tracks
        (`training.residual`)."""
        from epcjax.control.loop import true_estimate

        plant = self.core.plant_model(state.plant, self.smoothing)
        meas = _measurement(state)
        truth = true_estimate(plant, state.y[: plant.n_states], meas.t)
        ref = state.ref(meas.t)
        if shift is not None:
            ref = eqx.tree_at(lambda r: r.r, ref, ref.r + shift(ref.r))
        cmd, _ = self.ctrl(jnp.zeros(()), truth, ref, meas, TS)
        return _flow_action(meas, cmd.sigma)


def _measurement(state: EnvState):
    """The env's sensor readings at t_k as an `epcjax.control.base.Measurement` (x_pst [m], p_ch,
    p_sup [Pa], U_sup [V])."""
    from epcjax.control.base import Measurement

    m = state.meas
    return Measurement(t=state.k.astype(float) * TS, x_pst=m[0], p_ch=m[1], U_sup=m[3], p_sup=m[2])


def _flow_action(meas, sigma):
    """The env's ``"flow"`` / ``"sigma"`` action (1,) of the SMC's sigma_v at the measured
    pressures (its flow limits)."""
    from epcjax.control.base import flow_limits
    from epcjax.models import make_model

    lo, hi = flow_limits(make_model("m2"), meas.p_ch, meas.p_sup)
    return jnp.reshape(action_of_flow(sigma, lo, hi), (1,))  # NaN-safe in gradients at p_ch = p_amb


class ObserverSMCPolicy(MemoryPolicy):
    """SMC4: the SMC `SlidingMode` ``ctrl`` on the estimates of the high-gain observer
    ``observer`` (Section 5.5), which sees only the measured stroke; p_ch and p_sup as measured.
    A policy with memory (the observer's state): ``mem = init_memory(obs, state)`` at the
    episode start, then ``action, mem = act(key, obs, state, mem)`` every interval (the order of
    `epcjax.control.loop.init_state` and `~epcjax.control.loop.control`)."""

    core: ClutchCore
    ctrl: eqx.Module
    observer: eqx.Module

    def init_memory(self, obs, state: EnvState) -> dict:
        return self.observer.init(_measurement(state), TS)

    def act(self, key, obs, state: EnvState, mem: dict):
        meas = _measurement(state)
        est, mem = self.observer(mem, meas, None, TS)
        cmd, _ = self.ctrl(jnp.zeros(()), est, state.ref(meas.t), meas, TS)
        return _flow_action(meas, cmd.sigma), mem


def smc_observer_policy(core: ClutchCore, params: EnvParams, name: str = "SMC4") -> ObserverSMCPolicy:
    """The observer-based SMC baseline driving ``core`` like controller ``name`` of Table 5.1
    (SMC4: its tuning, the high-gain observer at the env's 5 ms)."""
    from epcjax.control.benchmark import smc_params
    from epcjax.control.observer import HighGainObserver
    from epcjax.control.smc import SlidingMode

    if core.action.name not in ("flow", "sigma"):
        raise ValueError(f"the SMC baseline needs action='flow' (M1/M0) or 'sigma' (M2), got {core.action!r}")
    return ObserverSMCPolicy(core, SlidingMode(**smc_params(name)), HighGainObserver.design(Ts=TS))


def smc_policy(core: ClutchCore, params: EnvParams, smc=None, name: str = "SMC3") -> SMCPolicy:
    """The SMC baseline driving ``core`` like controller ``name`` of Table 5.1 (its tuning)."""
    from epcjax.control.benchmark import smc_params
    from epcjax.control.smc import SlidingMode

    if core.action.name not in ("flow", "sigma"):
        raise ValueError(f"the SMC baseline needs action='flow' (M1/M0) or 'sigma' (M2), got {core.action!r}")
    ctrl = SlidingMode(**smc_params(name)) if smc is None else smc
    return SMCPolicy(core, ctrl, params.smoothing)

"""The SMC baseline as an env policy: the SMC (5.16)-(5.19) of `epcjax.control.smc` through the
env's ``"flow"`` (M1/M0: dynamic decomposition, Section 5.4.2) or ``"sigma"`` (M2) action.

The SMC reads the plant's own [x, v, a] and p_ch (full-state feedback, as Table 5.1's SIL
tests and `epcjax.control.loop.TrueState`), i.e. the env *state*, not the observation: it is a
privileged baseline. Its sigma_v is encoded as the env action a = sigma/sigma_max (sigma >= 0)
or sigma/|sigma_min| (sigma < 0), which the env decodes to the same sigma_v, so the valve
commands are those of `epcjax.control.benchmark.make_loop("SMC3")` (M0) / ``("SMC")`` (M2).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from envs.core import TS, ClutchCore, EnvParams, EnvState, action_of_flow
from epcjax.smoothing import DEFAULT, Smoothing


class SMCPolicy(eqx.Module):
    """``policy(key, obs, state) -> action``: the SMC `SlidingMode` ``ctrl`` on the true state
    of ``core``'s plant, encoded as a ``"flow"``/``"sigma"`` action."""

    core: ClutchCore
    ctrl: eqx.Module
    smoothing: Smoothing = DEFAULT

    def __call__(self, key, obs, state: EnvState, shift=None):
        """The action; ``shift(x_ref) -> dx`` [m], if given, offsets the reference the SMC tracks
        (`training.residual`)."""
        from epcjax.control.base import Measurement, flow_limits
        from epcjax.control.loop import true_estimate
        from epcjax.models import make_model

        plant = self.core.plant_model(state.plant, self.smoothing)
        n = plant.n_states
        t = state.k.astype(float) * TS
        truth = true_estimate(plant, state.y[:n], t)
        m = state.meas
        meas = Measurement(t=t, x_pst=m[0], p_ch=m[1], U_sup=m[3], p_sup=m[2])
        ref = state.ref(t)
        if shift is not None:
            ref = eqx.tree_at(lambda r: r.r, ref, ref.r + shift(ref.r))
        cmd, _ = self.ctrl(jnp.zeros(()), truth, ref, meas, TS)
        lo, hi = flow_limits(make_model("m2"), m[1], m[2])
        a = action_of_flow(cmd.sigma, lo, hi)  # NaN-safe in gradients at p_ch = p_amb
        return jnp.reshape(a, (1,))


def smc_policy(core: ClutchCore, params: EnvParams, smc=None, name: str = "SMC3") -> SMCPolicy:
    """The SMC baseline driving ``core`` like controller ``name`` of Table 5.1 (its tuning)."""
    from epcjax.control.benchmark import smc_params
    from epcjax.control.smc import SlidingMode

    if core.action.name not in ("flow", "sigma"):
        raise ValueError(f"the SMC baseline needs action='flow' (M1/M0) or 'sigma' (M2), got {core.action!r}")
    ctrl = SlidingMode(**smc_params(name)) if smc is None else smc
    return SMCPolicy(core, ctrl, params.smoothing)

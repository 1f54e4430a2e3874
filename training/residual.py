"""A residual policy: the SMC baseline plus a learned correction of its action or its reference.

Residual policy learning (Silver et al. 2018; Johannink et al. 2019): the learned part starts at
zero (its last layer is zeroed), so training starts from the baseline's behaviour (and the best
checkpoint is never worse than the baseline on the training evaluation) instead of rediscovering
a stabilising controller from scratch as the plain PPO and BPTT policies must. Here the base is
the thesis' SMC (5.16)-(5.19) with a Table 5.1 tuning (`training.baselines.SMCPolicy`,
full-state feedback, as the SMC3 baseline itself); the correction is an
`training.policy.MLPPolicy` with a tanh output, scaled by ``scale``, that reads the observation
and acts in one of the `ResidualPolicy` modes. It is trained by BPTT (`training.apg.train_apg`
with ``residual="SMC3"``) on the smooth M2 or M1 plant and evaluated on M0 like the others
(results: docs/rl.md, "SMC3 with a learned correction").

A checkpoint stores the MLP (`training.policy.save`) with ``meta["residual"]`` (the SMC tuning),
``residual_scale``, ``residual_mode``, ``residual_causal`` and ``residual_preview_keep``;
`wrap` rebuilds the policy for any env core.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .policy import MLPPolicy


MODES = ("action", "reference", "gain", "gain-gate")
# correction outputs per mode: "gain-gate" has a second output, the gate on the SMC's action
N_OUTPUTS = {"action": 1, "reference": 1, "gain": 1, "gain-gate": 2}


class ResidualPolicy(eqx.Module):
    """The SMC baseline with a learned correction, in one of three forms (``mode``):

    * ``"action"``: ``clip(base(key, obs, state) + scale * mlp(obs), -1, 1)``;
    * ``"reference"``: the SMC tracks ``x_ref + scale * X100 * mlp(obs)`` (a learned reference
      shaping; the sliding-mode loop does not fight it as it fights an additive action);
    * ``"gain"``: the SMC tracks ``x_ref (1 + scale * mlp(obs))``: the same shaping in proportion
      to the reference, so a zero reference stays zero (the piston is let go completely).
    * ``"gain-gate"``: ``"gain"`` with ``mlp(obs)[0]``, and the SMC's action multiplied by a
      gate ``1 + mlp(obs)[1]`` in [0, 2] (the env clips the product to [-1, 1]): the correction
      can switch the SMC off (no valve actuation, R7) where holding the valves closed tracks
      well enough (on M0 most of SMC3's actuations chatter between fill and exhaust while the
      reference is constant: bench/results/rl/actuations.md).

    Attributes:
        base: the baseline `training.baselines.SMCPolicy`.
        mlp: the learned correction (tanh output in [-1, 1]).
        scale: the correction's largest magnitude: action units [-] or a fraction of X100 (static).
        mode: one of `MODES` (static).
        preview: ``(start, stop, keep)``: the reference preview's slice of the observation and
            how many of its samples the correction sees, or ``None`` (all) (static). The
            samples after the first ``keep`` are replaced by the last one kept (``keep = 1``:
            the correction does not see the future reference at all). A correction that
            sees the next jump moves the piston before it, which leaves the +/-5 % band at the
            end of a ramp and so voids T1..T5 (Section 5.6); the SMC itself is causal.
    """

    base: eqx.Module
    mlp: MLPPolicy
    scale: float = eqx.field(static=True, default=0.5)
    mode: str = eqx.field(static=True, default="action")
    preview: tuple | None = eqx.field(static=True, default=None)

    def correction(self, obs):
        """The learned correction in [-1, 1] (before ``scale``)."""
        if self.preview is not None:
            a, b, keep = self.preview
            obs = obs.at[a + keep : b].set(obs[a + keep - 1])
        return self.mlp(obs)

    def __call__(self, key, obs, state):
        c = self.correction(obs)
        if self.mode in ("gain", "gain-gate"):
            a = self.base(key, obs, state, shift=lambda r: self.scale * r * c[0])
            return a if self.mode == "gain" else a * (1.0 + c[1])
        if self.mode == "reference":
            from epcjax.control.base import X100

            return self.base(key, obs, state, shift=lambda r: self.scale * X100 * c[0])
        return jnp.clip(self.base(key, obs, state) + self.scale * c, -1.0, 1.0)


def zero_output(mlp: MLPPolicy) -> MLPPolicy:
    """``mlp`` with its last layer zeroed: an exact zero correction (the baseline) at the start."""
    return eqx.tree_at(lambda p: (p.weights[-1], p.biases[-1]), mlp,
                       (jnp.zeros_like(mlp.weights[-1]), jnp.zeros_like(mlp.biases[-1])))  # fmt: skip


def make(core, params, mlp: MLPPolicy, base: str = "SMC3", scale: float = 0.5, mode: str = "action",
         causal: bool = False, preview_keep: int | None = None) -> ResidualPolicy:
    """The residual policy on ``core`` (an env with the ``"flow"``/``"sigma"`` action);
    ``causal``: hide the future reference from the correction; ``preview_keep``: let it see
    only the first that many preview samples (`ResidualPolicy.preview`)."""
    from .baselines import smc_policy

    if mode not in MODES:
        raise ValueError(f"residual mode must be one of {MODES}, got {mode!r}")
    n_out = mlp.weights[-1].shape[-1]
    if n_out != N_OUTPUTS[mode]:
        raise ValueError(f"residual mode {mode!r} needs a correction with {N_OUTPUTS[mode]} outputs, got {n_out}")
    if not (isinstance(scale, (int, float)) and 0.0 < float(scale) <= 2.0):
        raise ValueError(f"residual scale must be in (0, 2] (action units or X100), got {scale!r}")
    keep = 1 if causal else preview_keep
    if keep is not None and not (isinstance(keep, int) and 1 <= keep <= core.n_preview):
        raise ValueError(f"preview_keep must be an integer in [1, {core.n_preview}] (the env's n_preview), got {keep!r}")
    a = core.obs_names().index("ref_0")
    preview = None if keep is None or keep == core.n_preview else (a, a + core.n_preview, keep)
    return ResidualPolicy(smc_policy(core, params, name=base), mlp, float(scale), mode, preview)


def wrap(core, params, mlp: MLPPolicy, meta: dict) -> ResidualPolicy:
    """The policy of a residual checkpoint (``meta`` from `training.policy.load`) on ``core``;
    a ``meta`` without ``residual_mode``, ``residual_causal`` or ``residual_preview_keep`` gets
    "action", False and None (the correction sees the whole preview)."""
    return make(core, params, mlp, base=meta["residual"], scale=float(meta["residual_scale"]),
                mode=meta.get("residual_mode", "action"), causal=bool(meta.get("residual_causal", False)),
                preview_keep=meta.get("residual_preview_keep"))

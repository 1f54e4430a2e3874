"""The step-size controller of epcjax's solves, for the fused loop and for `diffrax.diffeqsolve`.

A PID controller (diffrax's ``pcoeff``/``icoeff`` convention) on the RMS norm of
``err / (atol + rtol max(|z|, |z_new|))``, with three additions the plants need:

* the factor is limited to ``[factormin, factormax]`` and does not grow on the step after a
  rejection (Hairer's rule: removes the reject/accept ping-pong at M0's valve impacts);
* steps land exactly on the input's switching instants ``jump_ts`` (no step straddles one);
* step sizes are quantised to ``step_bits`` significant bits, so that reverse mode, which replays
  steps from checkpoints in differently compiled code, takes exactly the forward pass's steps.

The fused loop (`_fused.integrate`) and the `diffrax.AbstractAdaptiveStepSizeController`
interface below call the same `decide` and `land`, so both loops take the same steps.
"""

from __future__ import annotations

from typing import Callable

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


class StepControl(eqx.Module):
    """The controller's static settings.

    Attributes:
        safety, factormin, factormax: the PID factor is ``safety * ...`` clipped to
            ``[factormin, factormax]`` (``1`` instead of ``factormax`` after a rejection).
        step_bits: significant bits of the step size (`quantise`).
        save_window: fused loop only: a step covers at most this many output times (saving then
            needs no inner loop); ``diffeqsolve`` needs no such cap.
    """

    safety: float = eqx.field(static=True, default=0.9)
    factormin: float = eqx.field(static=True, default=0.2)
    factormax: float = eqx.field(static=True, default=6.0)
    step_bits: int = eqx.field(static=True, default=9)
    save_window: int = eqx.field(static=True, default=8)


def quantise(h, bits: int):
    """``h`` rounded down to ``bits`` significant bits (exact: frexp, a power-of-two scaling,
    floor, ldexp).

    Why: reverse mode replays steps from checkpoints, and XLA compiles the replay differently
    from the forward pass, so its values differ in the last bit; the controller feeds those
    differences back into h and M0's valve impacts amplify them into other steps and wrong
    gradients. With h on a grid of relative spacing at most 2^(1 - bits) a last-bit difference
    moves h only if it lies within that bit of a grid point, so the replay takes the forward
    pass's steps (tests/solvers/test_fastpath.py::test_reverse_replays_the_steps). The
    controller loses less than 2^(1 - bits) of each step."""
    m, e = jnp.frexp(h)
    return jnp.ldexp(jnp.floor(m * float(2**bits)) / float(2**bits), e)


def _rms(x):
    return jnp.sqrt(jnp.mean(x**2))


class QuantisedPIDController(diffrax.AbstractAdaptiveStepSizeController):
    """PID step-size control with limited factors, landing on ``jump_ts`` and quantised steps
    (module docstring); a `diffrax.AbstractAdaptiveStepSizeController` for 1-D states.

    Attributes:
        rtol, atol: the mixed error test's tolerances.
        pcoeff, icoeff: PID coefficients (diffrax's convention; the I controller by default).
        jump_ts: switching instants [s] (sorted; may lie outside the interval) or ``None``.
        control: the static `StepControl` settings.
    """

    rtol: Float[Array, ""]
    atol: Float[Array, ""]
    pcoeff: Float[Array, ""] = 0.0
    icoeff: Float[Array, ""] = 1.0
    jump_ts: Float[Array, " n"] | None = None
    control: StepControl = eqx.field(static=True, default_factory=StepControl)
    norm: Callable = eqx.field(static=True, default=_rms)

    # --- the decisions both loops share ---------------------------------------------------------

    def next_jump(self, t):
        """The first switching instant after ``t`` (inf if none)."""
        if self.jump_ts is None or self.jump_ts.shape[-1] == 0:
            return jnp.asarray(jnp.inf, jnp.result_type(t, float))
        return jnp.min(jnp.where(self.jump_ts > t, self.jump_ts, jnp.inf))

    def land(self, t, h, t_end):
        """The end of a step of proposed size ``h`` from ``t``: ``(t_new, lands)``, where the
        step lands on ``t_end`` (the next switching instant or the horizon) if it would reach it."""
        lands = h >= t_end - t
        return jnp.where(lands, t_end, t + h), lands

    def decide(self, h, z, z_new, err, prev_inv_err, prev_rejected, error_order, *, force_accept=False, ok=True):
        """Accept or reject a step of size ``h`` from ``z`` to ``z_new`` with error estimate
        ``err`` and propose the next step size.

        ``force_accept``: accept whenever finite (fixed steps); ``ok``: a further condition for
        acceptance (the loop's own result). Returns ``(accept, finite, h_next, inv_err)``:
        ``finite`` whether the error and the new state are finite, ``inv_err`` the inverse scaled
        error norm (the PID memory).
        The control is not differentiated (as in diffrax): derivatives are those of the
        discretisation with its step sizes held fixed."""
        c = self.control
        sc = self.atol + self.rtol * jnp.maximum(jnp.abs(z), jnp.abs(z_new))
        en = jax.lax.stop_gradient(self.norm(err / sc))
        finite = jnp.isfinite(en) & jnp.all(jnp.isfinite(jax.lax.stop_gradient(z_new)))
        accept = finite & ((en <= 1.0) | force_accept) & ok
        k_err = error_order
        beta1 = (self.pcoeff + self.icoeff) / k_err
        beta2 = -self.pcoeff / k_err
        inv_err = 1.0 / jnp.maximum(jnp.where(finite, en, jnp.inf), 1e-10)
        fac_ok = c.safety * inv_err**beta1 * prev_inv_err**beta2
        fac_ok = jnp.clip(fac_ok, c.factormin, jnp.where(prev_rejected, 1.0, c.factormax))
        fac_rej = jnp.clip(c.safety * inv_err ** (1.0 / k_err), c.factormin, c.safety)
        fac = jnp.where(accept, fac_ok, jnp.where(finite, fac_rej, 0.25))
        h_next = quantise(jax.lax.stop_gradient(h * fac), c.step_bits)
        return accept, finite, h_next, inv_err

    @staticmethod
    def is_tiny(h_next, t):
        """Whether a proposed step fell below a few ulps of t (dt_min reached)."""
        return h_next < 16.0 * jnp.finfo(jnp.result_type(t, float)).eps * jnp.maximum(jnp.abs(t), 1.0)

    # --- diffrax's interface --------------------------------------------------------------------

    def wrap(self, direction):
        return self

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        if dt0 is None:
            raise ValueError("QuantisedPIDController needs an explicit dt0")
        t_new, _ = self.land(t0, jnp.asarray(dt0, jnp.result_type(t0, float)), self.next_jump(t0))
        state = (jnp.asarray(1.0, jnp.result_type(t0, float)), jnp.asarray(False))
        return t_new, state

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state):
        prev_inv_err, prev_rejected = controller_state
        if y_error is None:
            raise ValueError("QuantisedPIDController needs a solver with an error estimate")
        h = t1 - t0
        accept, _, h_next, inv_err = self.decide(h, y0, y1_candidate, y_error, prev_inv_err, prev_rejected,
                                                    error_order)  # fmt: skip
        next_t0 = jnp.where(accept, t1, t0)
        next_t1, _ = self.land(next_t0, h_next, self.next_jump(next_t0))
        made_jump = accept & jnp.any(jnp.asarray(self.jump_ts) == t1) if self.jump_ts is not None else False
        result = diffrax.RESULTS.where(~accept & self.is_tiny(h_next, t0), diffrax.RESULTS.dt_min_reached,
                                       diffrax.RESULTS.successful)  # fmt: skip
        state = (jnp.where(accept, inv_err, prev_inv_err), ~accept)
        return accept, next_t0, next_t1, made_jump, state, result

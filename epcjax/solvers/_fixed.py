"""Per-interval presets of a sampled-data loop: a fixed-step RK4 and the adaptive solve's config.

A sampled-data loop (a controller or an RL agent every T seconds) integrates its plant over one
short interval at a time under an input held over it. Both functions here take the model and the
inputs as arguments and name no plant; which one a plant may use (RK4 needs a non-stiff model)
is the caller's choice.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._config import SolverConfig


def rk4_interval(model, inputs, y, t0, T, n: int, save: bool = True):
    """Classical RK4 with ``n`` equal steps h = T/n over [t0, t0 + T], the input held at its
    value at t0.

    For non-stiff models only (no step-size or stability control: the step is stable while
    |h lambda| stays inside RK4's region, about 2.8 on the real axis).

    Args:
        model: anything with ``vector_field(t, y, u)`` (a `PlantModel`, or a wrapper of one).
        inputs: callable ``inputs(t, y, model) -> u`` (an `epcjax.inputs` schedule), evaluated
            once at (t0, y).
        y: (n_y,) state at t0.
        t0, T: interval start and length [s].
        n: number of steps (static).
        save: also return the state after each step.

    Returns:
        ``(y1, result_code, num_steps, ys)``: the state at t0 + T, 0 (int32; a fixed step does
        not fail), ``n`` (int32) and ys (n, n_y), the states after steps 1..n (``None`` without
        ``save``).
    """
    # hand-written (a lax.scan of the four stages) rather than diffeqsolve with a constant step:
    # the env steps millions of 5 ms intervals, and diffrax's loop bookkeeping per step would
    # cost more than the 3-state M2's stages themselves
    h = T / n
    u = inputs(t0, y, model)

    def f(yy):
        return model.vector_field(t0, yy, u)

    def body(yy, _):
        k1 = f(yy)
        k2 = f(yy + 0.5 * h * k1)
        k3 = f(yy + 0.5 * h * k2)
        k4 = f(yy + h * k3)
        y_next = yy + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return y_next, (y_next if save else None)

    y1, ys = jax.lax.scan(body, y, None, length=n)
    return y1, jnp.asarray(0, jnp.int32), jnp.asarray(n, jnp.int32), ys


def interval_config(stiff: bool, tol: float) -> SolverConfig:
    """The adaptive solve of one control interval (a few ms) at rtol = atol = ``tol``.

    Stiff models: the Rosenbrock method Rodas5P (one Jacobian per step; about 20x faster than
    Kvaerno5 + Newton on a stiff valve/chamber model at the same tolerance), dt0 = 1 us, at most
    16384 steps. Non-stiff models: Tsit5, dt0 = 100 us, at most 4096 steps.
    """
    if not stiff:
        return SolverConfig(solver="tsit5", rtol=tol, atol=tol, dt0=1e-4, max_steps=4096)
    return SolverConfig(solver="rodas5p", rtol=tol, atol=tol, dt0=1e-6, max_steps=16384)

"""One jitted integration of a model under an input: the Rosenbrock fast loop or diffrax."""

from __future__ import annotations

import dataclasses

import diffrax
import jax.numpy as jnp

from . import _prepare, _rosenbrock
from ._config import ROSENBROCK, SolverConfig, make_adjoint, make_solver
from ._jit import CPU_COMPILER_OPTIONS, FilterJit
from ._trajectory import Trajectory


def _rhs(t, z, args):
    model, inputs, scale = args
    y = z * scale
    return model.vector_field(t, y, inputs(t, y, model)) / scale



def _solve_rosenbrock(model, inputs, y0, t0, t1, ts, config: SolverConfig) -> Trajectory:
    """The Rosenbrock fast path (`epcjax.solvers._rosenbrock`), on the scaled state like the diffrax path."""
    _prepare.check_fixed_steps(model, config.fixed_steps)
    scale = jnp.asarray(model.state_scale, dtype=float)
    fast = _prepare.prepare_model(model)

    def step_rhs(t_start, t_stop):
        held = _prepare.hold(inputs, t_start)
        inp = inputs if held is None else held

        def f(t, z):
            y = z * scale
            return fast.vector_field(t, y, inp(t, y, fast)) / scale

        return f

    res = _rosenbrock.integrate(
        step_rhs, y0 / scale, t0, t1, ts, inputs.jump_times(),
        rtol=config.rtol, atol=config.atol, dt0=config.dt0, pcoeff=config.pcoeff, icoeff=config.icoeff,
        max_steps=config.max_steps, kind="lax" if config.adjoint == "forward" else "checkpointed",
        tableau=ROSENBROCK[config.solver], autonomous=_prepare.time_independent(model, inputs),
        fixed_steps=config.fixed_steps, sparsity=_prepare.jacobian_sparsity(model), checkpoints=config.checkpoints,
    )  # fmt: skip
    return Trajectory(
        t=ts,
        y=res.ys * scale,
        y_final=res.z_final * scale,
        result_code=res.result,
        t_reached=res.t_final,
        num_steps=res.num_steps,
        num_accepted=res.num_accepted,
        num_rejected=res.num_rejected,
        model_name=model.name,
        state_names=model.state_names,
    )


def _solve_impl(model, inputs, y0, t0, t1, ts, config: SolverConfig, progress: bool, event=None):
    if config.solver in ROSENBROCK:
        if event is None and not progress and config.adjoint != "direct":
            return _solve_rosenbrock(model, inputs, y0, t0, t1, ts, config)
        # events (the hard-mode phases of epcjax.solvers._hybrid), progress bars and the direct adjoint
        # are diffrax's: use its Kvaerno5 + Newton at the same tolerances there
        config = dataclasses.replace(config, solver="kvaerno5", root_finder="newton", fixed_steps=0)
    scale = jnp.asarray(model.state_scale, dtype=float)
    controller = diffrax.PIDController(
        rtol=config.rtol, atol=config.atol, pcoeff=config.pcoeff, icoeff=config.icoeff
    )
    jumps = inputs.jump_times()
    if jumps is not None and jumps.shape[-1] > 0:
        controller = diffrax.ClipStepSizeController(controller, jump_ts=jumps)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_rhs),
        make_solver(config),
        t0,
        t1,
        config.dt0,
        y0 / scale,
        args=(model, inputs, scale),
        saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(t1=True)]),
        stepsize_controller=controller,
        max_steps=config.max_steps,
        throw=False,
        adjoint=make_adjoint(config),
        progress_meter=diffrax.TqdmProgressMeter() if progress else diffrax.NoProgressMeter(),
        event=event,
    )
    ys, y_last = sol.ys
    _, t_last = sol.ts
    return Trajectory(
        t=ts,
        y=ys * scale,
        y_final=y_last[-1] * scale,
        result_code=sol.result._value,
        t_reached=t_last[-1],
        num_steps=sol.stats["num_steps"],
        num_accepted=sol.stats["num_accepted_steps"],
        num_rejected=sol.stats["num_rejected_steps"],
        model_name=model.name,
        state_names=model.state_names,
    )



def solve_options(model, inputs, y0, t0, t1, ts, config, progress, event=None) -> dict:
    """The CPU compiler options of a solve: none (XLA's defaults) on the Rosenbrock fast path,
    `CPU_COMPILER_OPTIONS` on the diffrax paths (see `FilterJit`)."""
    fast = config.solver in ROSENBROCK and event is None and not progress and config.adjoint != "direct"
    return {} if fast else CPU_COMPILER_OPTIONS


solve_jit = FilterJit(_solve_impl, options=solve_options)


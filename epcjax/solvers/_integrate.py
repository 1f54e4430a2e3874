"""One jitted integration of a model under an input: the fused Rosenbrock loop or diffeqsolve.

Both run on the scaled state ``z = y / model.state_scale`` (one rtol/atol pair means the same for
every state, and the Jacobians are well conditioned). A Rosenbrock solver runs in the fused loop
(`_fused.integrate`) unless an event, a progress meter or ``adjoint="direct"`` is asked for; then
the same solver object runs in `diffrax.diffeqsolve` under the same step-size controller
(`QuantisedPIDController`), so both take the same steps. diffrax's own solvers run under
`diffrax.PIDController` clipped to the input's switching instants. The method never changes silently: the
returned `Trajectory.path` says which loop ran.
"""

from __future__ import annotations

import dataclasses

import diffrax
import jax.numpy as jnp

from . import _fused, _prepare
from ._config import SolverConfig, make_adjoint, make_solver
from ._controller import QuantisedPIDController
from ._jit import CPU_COMPILER_OPTIONS, FilterJit
from ._results import RESULTS, from_code
from ._rosenbrock import AbstractRosenbrock
from ._trajectory import Trajectory


def _rhs(t, z, args):
    model, inputs, scale = args
    y = z * scale
    return model.vector_field(t, y, inputs(t, y, model)) / scale


def uses_fused_loop(config: SolverConfig, progress: bool, event=None) -> bool:
    """Whether a solve with ``config`` runs in the fused Rosenbrock loop (else diffeqsolve)."""
    return config.is_rosenbrock and event is None and not progress and config.adjoint != "direct"


def _solve_fused(model, inputs, y0, t0, t1, ts, config: SolverConfig) -> Trajectory:
    _prepare.check_fixed_steps(model, config.fixed_steps)
    scale = jnp.asarray(model.state_scale, dtype=float)
    fast, solver = _prepare.for_rosenbrock(model, inputs, t0, config.solver)

    def step_rhs(t_start, t_stop):
        held = inputs.held(t_start)
        inp = inputs if held is None else held

        def f(t, z):
            y = z * scale
            return fast.vector_field(t, y, inp(t, y, fast)) / scale

        return f

    res = _fused.integrate(
        step_rhs, y0 / scale, t0, t1, ts, inputs.jump_times(),
        rtol=config.rtol, atol=config.atol, dt0=config.dt0, pcoeff=config.pcoeff, icoeff=config.icoeff,
        max_steps=config.max_steps, kind="lax" if config.adjoint == "forward" else "checkpointed",
        solver=solver, control=config.step_control, autonomous=solver.autonomous,
        fixed_steps=config.fixed_steps, sparsity=solver.sparsity, checkpoints=config.checkpoints,
    )  # fmt: skip
    return Trajectory(
        t=ts, y=res.ys * scale, y_final=res.z_final * scale, result=from_code(res.result), t_reached=res.t_final,
        num_steps=res.num_steps, num_accepted=res.num_accepted, num_rejected=res.num_rejected,
        model_name=model.name, state_names=model.state_names, path="fused",
    )  # fmt: skip


def _solve_diffrax(model, inputs, y0, t0, t1, ts, config: SolverConfig, progress: bool, event=None) -> Trajectory:
    if config.fixed_steps > 0:
        raise ValueError("SolverConfig.fixed_steps > 0 runs in the fused loop only: it cannot be combined with "
                         "an event, a progress meter or adjoint='direct'")  # fmt: skip
    scale = jnp.asarray(model.state_scale, dtype=float)
    solver = make_solver(config)
    jumps = inputs.jump_times()
    jumps = None if jumps is None or jumps.shape[-1] == 0 else jnp.asarray(jumps, float)
    if isinstance(solver, AbstractRosenbrock):  # as the fused loop runs it, under its controller: the same steps
        model, solver = _prepare.for_rosenbrock(model, inputs, t0, solver)
        controller = QuantisedPIDController(rtol=config.rtol, atol=config.atol, pcoeff=config.pcoeff,
                                            icoeff=config.icoeff, jump_ts=jumps, control=config.step_control)  # fmt: skip
    else:
        controller = diffrax.PIDController(rtol=config.rtol, atol=config.atol, pcoeff=config.pcoeff, icoeff=config.icoeff)
        if jumps is not None:
            controller = diffrax.ClipStepSizeController(controller, jump_ts=jumps)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_rhs), solver, t0, t1, config.dt0, y0 / scale, args=(model, inputs, scale),
        saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(t1=True)]),
        stepsize_controller=controller, max_steps=config.max_steps, throw=False, adjoint=make_adjoint(config),
        progress_meter=diffrax.TqdmProgressMeter() if progress else diffrax.NoProgressMeter(), event=event,
    )  # fmt: skip
    ys, y_last = sol.ys
    _, t_last = sol.ts
    return Trajectory(
        t=ts, y=ys * scale, y_final=y_last[-1] * scale, result=RESULTS.promote(sol.result), t_reached=t_last[-1],
        num_steps=sol.stats["num_steps"], num_accepted=sol.stats["num_accepted_steps"],
        num_rejected=sol.stats["num_rejected_steps"], model_name=model.name, state_names=model.state_names,
        path="diffeqsolve",
    )  # fmt: skip


def _solve_impl(model, inputs, y0, t0, t1, ts, config: SolverConfig, progress: bool, event=None):
    if uses_fused_loop(config, progress, event):
        return _solve_fused(model, inputs, y0, t0, t1, ts, config)
    return _solve_diffrax(model, inputs, y0, t0, t1, ts, config, progress, event)


def solve_options(model, inputs, y0, t0, t1, ts, config, progress, event=None) -> dict:
    """The CPU compiler options of a solve: none (XLA's defaults) in the fused loop,
    `CPU_COMPILER_OPTIONS` on the diffeqsolve path (see `FilterJit`)."""
    return {} if uses_fused_loop(config, progress, event) else CPU_COMPILER_OPTIONS


solve_jit = FilterJit(_solve_impl, options=solve_options)


def solve_compiled(model, inputs, y0, t0, t1, ts, config: SolverConfig, progress: bool = False) -> Trajectory:
    """`solve_jit`, with the stages of a Rosenbrock solver whose ``rolled_stages`` is ``None`` (the
    default; not a W-method, `_fused.rolled_under_reverse`) under the checkpointed adjoint chosen by
    use outside the jit (`_fused.stages_by_use`):
    unrolled when the solve is run, rolled when it is differentiated in reverse mode. Outside the
    jit, a ``jax.grad`` of it traces only the rolled program (inside, `_fused.integrate` makes
    the same choice after tracing both)."""
    solver = config.solver  # a Rosenbrock solver wherever the fused loop runs
    if uses_fused_loop(config, progress) and config.adjoint != "forward" and _fused.rolled_under_reverse(solver):

        def solve_with(rolled: bool, operands) -> Trajectory:
            model, inputs, y0, t0, t1, ts, config = operands
            config = dataclasses.replace(config, solver=dataclasses.replace(solver, rolled_stages=rolled))
            return solve_jit(model, inputs, y0, t0, t1, ts, config, progress)

        return _fused.stages_by_use(solve_with, (model, inputs, y0, t0, t1, ts, config))
    return solve_jit(model, inputs, y0, t0, t1, ts, config, progress)

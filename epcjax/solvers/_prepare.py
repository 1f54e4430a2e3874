"""What a Rosenbrock solve asks of the model and the input before it runs (no plant named here).

The vector field is evaluated ~10-20 times per solver step, and on a CPU one evaluation costs
the number of XLA kernels it launches, not its arithmetic. Two pieces launch many small kernels
for little work and have exact rewrites that the model and the input declare themselves:

* the input's schedule lookup (a search over the switching instants), although the input is
  constant on a step (steps never straddle a switch): `Input.held`;
* the PCHIP load characteristic's knot slopes, recomputed at every call:
  `PlantModel.for_fast_loop` (`PchipTable.precomputed`).
"""

from __future__ import annotations

import dataclasses

from ..inputs import Input
from ..models.base import PlantModel
from ._rosenbrock import AbstractRosenbrock


def time_independent(model: PlantModel, inputs: Input, t) -> bool:
    """Whether dy/dt does not depend on t within a step that starts at ``t`` (the Rosenbrock
    stages then need no df/dt): the model does not depend on time and the input on that step
    is constant."""
    held = inputs.held(t)
    return (not model.depends_on_time) and (inputs if held is None else held).is_constant


def for_rosenbrock(model: PlantModel, inputs: Input, t0, solver: AbstractRosenbrock):
    """``(model, solver)`` as both loops run them: the model with its load tables precomputed
    (an exact rewrite), the solver with the model's Jacobian sparsity (scaling the states keeps
    the pattern) unless it has its own, and without df/dt where neither the model nor the held
    input depends on t (steps land on the switching instants)."""
    sparsity = solver.sparsity if solver.sparsity is not None else model.jacobian_sparsity()
    autonomous = solver.autonomous or time_independent(model, inputs, t0)
    return model.for_fast_loop(), dataclasses.replace(solver, sparsity=sparsity, autonomous=autonomous)


def check_fixed_steps(model: PlantModel, fixed_steps: int) -> None:
    """Raise ValueError if fixed steps are requested for a model that declares them unsafe."""
    if fixed_steps > 0 and not model.fixed_steps_safe:
        raise ValueError(
            f"SolverConfig.fixed_steps={fixed_steps} is not supported for {model.name.upper()} (it declares "
            f"fixed_steps_safe=False: its stiff valve contacts make fixed Rosenbrock steps diverge); use "
            f"fixed_steps=0 (adaptive)"
        )

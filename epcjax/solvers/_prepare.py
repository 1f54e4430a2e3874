"""What the fused loop asks of a model and an input before it runs (nothing plant-specific here).

The vector field is evaluated ~10-20 times per solver step, and on a CPU one evaluation costs
the number of XLA kernels it launches, not its arithmetic. Two pieces launch many small kernels
for little work and have exact rewrites that the model and the input declare themselves:

* the input's schedule lookup (a search over the switching instants), although the input is
  constant on a step (steps never straddle a switch): `Input.held`;
* the PCHIP load characteristic's knot slopes, recomputed at every call:
  `PlantModel.for_fast_loop` (`PchipTable.precomputed`).
"""

from __future__ import annotations

from ..inputs import Input
from ..models.base import PlantModel, Sparsity


def prepare_model(model: PlantModel) -> PlantModel:
    """``model`` with its load tables precomputed (`PlantModel.for_fast_loop`; same values)."""
    return model.for_fast_loop()


def hold(inputs: Input, t) -> Input | None:
    """The input on the solver step that starts at ``t`` without a time lookup (`Input.held`),
    or ``None`` for inputs without such a form (those are evaluated at the stage times)."""
    return inputs.held(t)


def time_independent(model: PlantModel, inputs: Input, t) -> bool:
    """Whether dy/dt does not depend on t within a step that starts at ``t`` (the Rosenbrock
    stages then need no df/dt): the model does not depend on time and the input on that step
    is constant."""
    held = inputs.held(t)
    return (not model.depends_on_time) and (inputs if held is None else held).is_constant


def jacobian_sparsity(model: PlantModel) -> Sparsity | None:
    """The model's own `Sparsity` of df/dy (`PlantModel.jacobian_sparsity`), or ``None``."""
    return model.jacobian_sparsity()


def check_fixed_steps(model: PlantModel, fixed_steps: int) -> None:
    """Raise ValueError if fixed steps are requested for a model that declares them unsafe."""
    if fixed_steps > 0 and not model.fixed_steps_safe:
        raise ValueError(
            f"SolverConfig.fixed_steps={fixed_steps} is not supported for {model.name.upper()} (it declares "
            f"fixed_steps_safe=False: its stiff valve contacts make fixed Rosenbrock steps diverge); use "
            f"fixed_steps=0 (adaptive)"
        )

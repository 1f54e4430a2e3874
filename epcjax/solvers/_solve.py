"""``solve(model, inputs, y0, t1)``: integrate any plant model under any input onto an output grid.

* **State scaling.** The solver works on ``z = y / model.state_scale`` (pressures ~1e5 Pa,
  strokes ~1e-3 m, currents ~1 A), so one ``rtol``/``atol`` pair means the same for every state
  (``atol=1e-6`` is 0.1 Pa on p_ch and 1 nm on a valve stroke).
* **Jump times.** No step straddles one of the input's switching instants.
* **Failure is a value.** The trajectory carries its `RESULTS` item, the time reached and the
  step counts; `Trajectory.check` (called by `solve` unless ``throw=False``) raises `SolveError`
  naming the model, the scenario, the result and the time reached, or, under ``jit``/``vmap``,
  fails at run time through `equinox.error_if`.
* **No recompilation** for new parameter values, initial states, input schedules of the same
  shape, horizons or tolerances (traced leaves); static: the model class, the smoothing mode
  (hard or smooth), the solver object and the output-grid length.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ..inputs import Input, adapt_to_model
from ..models.base import HybridPlant, PlantModel
from ..validation import is_concrete
from ._config import SolverConfig
from ._hybrid import solve_hybrid
from ._integrate import solve_compiled
from ._trajectory import Trajectory


def check_y0(model: PlantModel, y0) -> None:
    if not is_concrete(y0):
        return
    y = np.asarray(y0, dtype=float)
    if y.shape[-1] != model.n_states:
        raise ValueError(f"y0 for {model.name} needs {model.n_states} states {model.state_names}, got shape {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError(f"y0 must be finite, got {y}")
    for name in ("m_ch", "p_ch"):
        if name in model.state_names:
            v = y[..., model.state_names.index(name)]
            if not np.all(v > 0):
                raise ValueError(f"initial {name} must be > 0, got {v}")


def needs_hybrid(model) -> bool:
    """A hard-mode hybrid plant (M0) in its default discrete mode is solved phase by phase
    (`epcjax.solvers.solve_hybrid`)."""
    return isinstance(model, HybridPlant) and model.needs_phases()


def output_grid(t0: float, t1, n_save: int) -> Array:
    """``n_save`` equally spaced output times on [t0, t1]."""
    return jnp.linspace(t0, t1, n_save)


def solve(
    model: PlantModel,
    inputs: Input,
    y0,
    t1,
    *,
    t0: float = 0.0,
    ts=None,
    n_save: int = 1401,
    config: SolverConfig | None = None,
    throw: bool = True,
    progress: bool = False,
    scenario: str | None = None,
) -> Trajectory:
    """Integrate ``model`` under ``inputs`` from ``y0`` at ``t0`` to ``t1`` [s].

    A Rosenbrock solver (the default `Rodas5P`) runs in the fused loop; with an event, a
    progress meter or ``adjoint="direct"`` the same method runs in `diffrax.diffeqsolve`
    (`Trajectory.path`). Hard-mode M0 is solved phase by phase with events
    (`epcjax.solvers.solve_hybrid`: exact stick-slip and current release), a host-side loop over
    jitted segments with the configured solver: use smooth models inside ``jit``/``vmap``.

    Args:
        ts: output times (default: ``n_save`` equally spaced points on [t0, t1]).
        config: `SolverConfig` (default: Rodas5P, rtol = atol = 1e-6).
        throw: raise `SolveError` on failure; under ``jit``/``vmap`` an `equinox.error_if` run-time
            error instead (pass ``throw=False`` there and inspect ``Trajectory.result``).
        progress: show a tqdm progress bar (a separate compilation).
        scenario: a name for the error message.
    """
    config = SolverConfig() if config is None else config
    inputs = adapt_to_model(inputs, model)
    check_y0(model, y0)
    y0 = jnp.asarray(y0, dtype=float)
    if ts is None:
        ts = output_grid(t0, t1, n_save)
    ts = jnp.asarray(ts, dtype=float)
    if needs_hybrid(model):
        traj = solve_hybrid(model, inputs, y0, t0, t1, ts, config, progress=progress)
    else:
        traj = solve_compiled(model, inputs, y0, jnp.asarray(t0, dtype=float), jnp.asarray(t1, dtype=float), ts, config,
                              progress)  # fmt: skip
    if throw:
        traj = traj.check(scenario)
    return traj


def simulate(model: PlantModel, scenario: str, *, t1=None, **kwargs) -> Trajectory:
    """Run the named scenario of MODEL.md 6 on ``model`` (``t1`` overrides its horizon)."""
    from ..scenarios import get_scenario

    setup = get_scenario(scenario).setup(model.name)
    return solve(model, setup.inputs, setup.y0, setup.t1 if t1 is None else t1, t0=setup.t0,
                 scenario=scenario, **kwargs)  # fmt: skip


def evaluate_outputs(model: PlantModel, inputs: Input, traj: Trajectory) -> dict[str, Array]:
    """The model's algebraic outputs (`PlantModel.outputs`) along a trajectory, shape (n_t, ...)."""
    return _outputs_jit(model, adapt_to_model(inputs, model), traj.t, traj.y)


@eqx.filter_jit
def _outputs_jit(model, inputs, t, y):
    return jax.vmap(lambda tt, yy: model.outputs(tt, yy, inputs(tt, yy, model)))(t, y)

"""A solve's result: the trajectory on its output grid and how the solve ended."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..validation import is_concrete
from ._results import RESULTS, from_code, result_code

PATHS = ("fused", "diffeqsolve", "hybrid")


class SolveError(RuntimeError):
    """A solve did not reach its end time (carries the result and where it stopped)."""


def result_message(code) -> str:
    """The message of an integer result code (``"success"`` for 0)."""
    return RESULTS[from_code(int(code))] or "success"


class Trajectory(eqx.Module):
    """A solution on its output grid.

    Attributes:
        t: output times [s], shape (n_t,).
        y: states, shape (n_t, n_states), columns named by ``state_names`` (SI units).
        y_final: the state where the solve stopped.
        result: how the solve ended, a `RESULTS` item (``RESULTS.successful``, ...);
            ``result_code`` is its integer, for files.
        t_reached: where the solve stopped [s].
        num_steps, num_accepted, num_rejected: solver step counts.
        path: which integration ran (static): ``"fused"`` (the fused Rosenbrock loop),
            ``"diffeqsolve"`` (`diffrax.diffeqsolve`) or ``"hybrid"`` (phase by phase with events).
    """

    t: Float[Array, " n_t"]
    y: Float[Array, "n_t n_states"]
    y_final: Float[Array, " n_states"]
    result: RESULTS
    t_reached: Array
    num_steps: Array
    num_accepted: Array
    num_rejected: Array
    model_name: str = eqx.field(static=True)
    state_names: tuple[str, ...] = eqx.field(static=True)
    path: str = eqx.field(static=True, default="fused")

    def __check_init__(self):
        if self.path not in PATHS:
            raise ValueError(f"Trajectory.path must be one of {PATHS}, got {self.path!r}")

    @property
    def result_code(self) -> Array:
        """The integer code of `result` (0 = success), for files and host-side checks."""
        return result_code(self.result)

    def state(self, name: str) -> Array:
        """The column of state ``name`` (e.g. ``"p_ch"``)."""
        try:
            k = self.state_names.index(name)
        except ValueError:
            raise KeyError(f"{self.model_name} has no state {name!r}; states: {self.state_names}") from None
        return self.y[..., k]

    @property
    def ok(self) -> bool:
        return bool(np.all(np.asarray(self.result_code) == 0))

    def check(self, scenario: str | None = None) -> "Trajectory":
        """Raise `SolveError` unless the solve succeeded; return ``self``.

        Outside ``jit`` the error names the model, the scenario, the result, the time reached
        and the steps taken; inside ``jit``/``vmap`` the check is `equinox.error_if` on the
        result (a runtime error with the model and scenario)."""
        if not is_concrete(self.result_code):
            what = f"{self.model_name.upper()} solve failed on scenario {scenario if scenario else '<custom>'}"
            y = eqx.error_if(self.y, jnp.any(self.result_code != 0), what)
            return eqx.tree_at(lambda tr: tr.y, self, y)
        codes = np.atleast_1d(np.asarray(self.result_code))
        if np.all(codes == 0):
            return self
        k = int(np.argmax(codes != 0))
        t_reached = np.atleast_1d(np.asarray(self.t_reached))[k]
        t_end = np.atleast_2d(np.asarray(self.t))[min(k, np.atleast_2d(np.asarray(self.t)).shape[0] - 1), -1]
        steps = np.atleast_1d(np.asarray(self.num_steps))[k]
        where = f" (batch member {k})" if codes.size > 1 else ""
        raise SolveError(
            f"{self.model_name.upper()} solve failed{where} on scenario "
            f"{scenario if scenario else '<custom>'}: diffrax result {int(codes[k])} "
            f"({result_message(codes[k]).splitlines()[0]}) at t = {float(t_reached):.6g} s of "
            f"{float(t_end):.6g} s, after {int(steps)} steps"
        )

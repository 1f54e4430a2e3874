"""Solver configuration: which method, tolerances, step control, adjoint."""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from ..validation import is_concrete
from ._controller import StepControl
from ._rosenbrock import ROSENBROCK_METHODS, AbstractRosenbrock, Rodas5P

IMPLICIT = {"kvaerno3": diffrax.Kvaerno3, "kvaerno4": diffrax.Kvaerno4, "kvaerno5": diffrax.Kvaerno5}
EXPLICIT = {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "dopri8": diffrax.Dopri8}
ROSENBROCK = dict(ROSENBROCK_METHODS)
# The names the command line and the Gymnasium kwargs accept (strings live only at those edges;
# `SolverConfig` turns them into solver objects).
SOLVERS = {**IMPLICIT, **EXPLICIT, **ROSENBROCK}
ROOT_FINDERS = ("newton", "chord", "verychord")
ADJOINTS = ("recursive", "forward", "direct")


def _leaf(default):
    return eqx.field(converter=lambda v: jnp.asarray(v, dtype=float), default=default)


def as_solver(solver) -> diffrax.AbstractSolver:
    """A solver object from a solver object or one of the names of `SOLVERS`."""
    if isinstance(solver, str):
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {sorted(SOLVERS)} or a diffrax solver, got {solver!r}")
        return SOLVERS[solver]()
    if isinstance(solver, type) and issubclass(solver, diffrax.AbstractSolver):
        return solver()
    if not isinstance(solver, diffrax.AbstractSolver):
        raise TypeError(f"solver must be a diffrax.AbstractSolver (e.g. epcjax.Rodas5P()) or a name, got {solver!r}")
    return solver


def solver_name(solver: diffrax.AbstractSolver) -> str:
    """The short name of a solver as written to files (``"rodas5p"``, ``"kvaerno5"``, ...)."""
    for name, cls in SOLVERS.items():
        if type(solver) is cls:
            return name
    return type(solver).__name__


class SolverConfig(eqx.Module):
    """How to solve.

    Attributes:
        solver: a diffrax solver object (static), or one of the names of `SOLVERS`, turned into
            one: `Rodas5P` (the default) and `Rodas4`, Rosenbrock methods for the stiff M0/M1
            (one Jacobian per step; ``root_finder`` does not apply), the W-method `ROS34PW2`
            (order 3; exact derivatives of its discretisation without second derivatives of f:
            the derivative solver), diffrax's implicit Kvaerno3/4/5 or explicit Tsit5/Dopri5/8
            (the non-stiff M2). A Rosenbrock method runs in the fused loop unless an event, a
            progress meter or ``adjoint="direct"`` is asked for; then the same method runs in
            `diffrax.diffeqsolve` (`Trajectory.path` tells which).
        root_finder: ``"newton"`` (optimistix.Newton, re-linearised every iteration),
            ``"chord"`` (one Jacobian per step) or ``"verychord"`` (diffrax's default) (static);
            the implicit Kvaerno methods only.
        rtol, atol: step-control tolerances; ``atol`` in units of the model's state scale.
        pcoeff, icoeff: PID step-size controller coefficients.
        dt0: first step [s].
        max_steps: step budget (static), sized for the longest scenario.
        adjoint: ``"recursive"`` (reverse mode, checkpointed; the default), ``"forward"``
            (`diffrax.ForwardMode`, needed by ``jax.jacfwd``/``jvp``) or ``"direct"`` (static).
        fixed_steps: 0 (adaptive, the default) or N > 0: N equal steps of a Rosenbrock
            ``solver`` over [t0, t1], no error control (static). For short intervals with a
            constant input (the 5 ms control steps of a sampled-data loop, an env on M2).
            Refused (ValueError) for models that declare it unsafe
            (`PlantModel.fixed_steps_safe`, e.g. M0, whose valve contacts make fixed steps diverge).
        checkpoints: reverse mode only: how many step states the backward pass keeps (static).
            ``None`` (the default): in the fused loop every step's (``max_steps`` slots,
            allocated only under reverse-mode AD: about ``max_steps * (n + 4) * 8`` bytes per
            solve), so no step is recomputed; in diffrax its default. An int bounds the memory
            of vmapped reverse-mode solves: the backward pass then recomputes steps from the
            checkpoints, with the same result (the quantised step sizes of `StepControl` make a
            replay take the forward pass's steps).
        step_control: the fused loop's `StepControl` (factor limits, step-size quantisation,
            output times per step) (static).
    """

    solver: diffrax.AbstractSolver = eqx.field(static=True, converter=as_solver, default_factory=Rodas5P)
    root_finder: str = eqx.field(static=True, default="newton")
    rtol: Float[Array, ""] = _leaf(1e-6)
    atol: Float[Array, ""] = _leaf(1e-6)
    pcoeff: Float[Array, ""] = _leaf(0.0)
    icoeff: Float[Array, ""] = _leaf(1.0)
    dt0: Float[Array, ""] = _leaf(1e-6)
    max_steps: int = eqx.field(static=True, default=100_000)
    adjoint: str = eqx.field(static=True, default="recursive")
    fixed_steps: int = eqx.field(static=True, default=0)
    checkpoints: int | None = eqx.field(static=True, default=None)
    step_control: StepControl = eqx.field(static=True, default_factory=StepControl)

    def __check_init__(self):
        if self.root_finder not in ROOT_FINDERS:
            raise ValueError(f"root_finder must be one of {ROOT_FINDERS}, got {self.root_finder!r}")
        if self.adjoint not in ADJOINTS:
            raise ValueError(f"adjoint must be one of {ADJOINTS}, got {self.adjoint!r}")
        if is_concrete((self.rtol, self.atol, self.dt0)):
            for name in ("rtol", "atol", "dt0"):
                v = float(getattr(self, name))
                if not (np.isfinite(v) and v > 0):
                    raise ValueError(f"SolverConfig.{name} must be > 0, got {v}")
        if not self.max_steps > 0:
            raise ValueError(f"SolverConfig.max_steps must be > 0, got {self.max_steps}")
        if self.fixed_steps < 0 or (self.fixed_steps > 0 and not self.is_rosenbrock):
            raise ValueError(f"SolverConfig.fixed_steps must be 0 or, with a Rosenbrock solver {sorted(ROSENBROCK)}, "
                             f"> 0; got {self.fixed_steps} with {self.solver_name!r}")  # fmt: skip
        if self.checkpoints is not None and (isinstance(self.checkpoints, bool) or not isinstance(self.checkpoints, (int, np.integer)) or self.checkpoints < 1):
            raise ValueError(f"SolverConfig.checkpoints must be None or an integer >= 1, got {self.checkpoints!r}")

    @property
    def solver_name(self) -> str:
        """The solver's short name (``"rodas5p"``, ...), as written to files."""
        return solver_name(self.solver)

    @property
    def is_rosenbrock(self) -> bool:
        return isinstance(self.solver, AbstractRosenbrock)


def make_solver(config: SolverConfig) -> diffrax.AbstractSolver:
    """The configured solver, with the configured root finder for diffrax's implicit methods."""
    solver = config.solver
    if not isinstance(solver, diffrax.AbstractImplicitSolver):
        return solver
    if config.root_finder == "newton":
        root = optx.Newton(rtol=config.rtol, atol=config.atol)
    elif config.root_finder == "chord":
        root = optx.Chord(rtol=config.rtol, atol=config.atol)
    else:
        root = diffrax.VeryChord(rtol=config.rtol, atol=config.atol)
    return eqx.tree_at(lambda s: s.root_finder, solver, root)


def make_adjoint(config: SolverConfig):
    return {
        "recursive": diffrax.RecursiveCheckpointAdjoint(checkpoints=config.checkpoints),
        "forward": diffrax.ForwardMode(),
        "direct": diffrax.DirectAdjoint(),
    }[config.adjoint]

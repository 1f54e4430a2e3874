"""Solver configuration: which method, tolerances, step control, adjoint."""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from ..validation import is_concrete
from . import _rosenbrock

IMPLICIT = {"kvaerno3": diffrax.Kvaerno3, "kvaerno4": diffrax.Kvaerno4, "kvaerno5": diffrax.Kvaerno5}
EXPLICIT = {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "dopri8": diffrax.Dopri8}
# Linearly implicit methods of `epcjax.solvers._rosenbrock` (one Jacobian per step, own loop; no root finder).
ROSENBROCK = dict(_rosenbrock.TABLEAUS)
SOLVERS = {**IMPLICIT, **EXPLICIT, **ROSENBROCK}
ROOT_FINDERS = ("newton", "chord", "verychord")
ADJOINTS = ("recursive", "forward", "direct")


def _leaf(default):
    return eqx.field(converter=lambda v: jnp.asarray(v, dtype=float), default=default)


class SolverConfig(eqx.Module):
    """How to solve.

    Attributes:
        solver: one of `SOLVERS` (static): the implicit Kvaerno methods, the explicit Tsit5/Dopri
            (non-stiff M2), or the Rosenbrock methods ``"rodas5p"``/``"rodas4"`` (stiff M0/M1: one
            Jacobian per step, `epcjax.solvers._rosenbrock`; ``root_finder`` does not apply to them) and
            the W-method ``"ros34pw2"`` (order 3; its Jacobian is held constant for AD, exact for a
            W-method: on M0 clutching at 2e-6, S(t) 0.63 s against Rodas5P's 1.86 s, a reverse
            gradient 0.80 s against 0.88 s, a 1.9x slower plain solve; docs/performance.md).
        root_finder: ``"newton"`` (optimistix.Newton, re-linearised every iteration),
            ``"chord"`` (one Jacobian per step) or ``"verychord"`` (diffrax's default) (static).
        rtol, atol: step-control tolerances; ``atol`` in units of the model's state scale.
        pcoeff, icoeff: PID step-size controller coefficients.
        dt0: first step [s].
        max_steps: step budget (static), sized for the longest scenario.
        adjoint: ``"recursive"`` (reverse mode, checkpointed; the default), ``"forward"``
            (`diffrax.ForwardMode`, needed by ``jax.jacfwd``/``jvp``) or ``"direct"`` (static).
        fixed_steps: 0 (adaptive, the default) or N > 0: N equal steps of a Rosenbrock
            ``solver`` over [t0, t1], no error control (static). For short intervals with a
            constant input, e.g. the 5 ms control steps of a sampled-data loop or an env on M2;
            ``bench/throughput.py`` checks its error against the adaptive solve (M1: slow
            convergence in v_pst, see docs/performance.md). Refused (ValueError) for M0, where
            fixed Rosenbrock steps diverge (`epcjax.solvers._prepare.FIXED_STEP_UNSAFE`).
        checkpoints: reverse mode (``adjoint="recursive"``) only: how many step states the
            backward pass keeps (static). ``None`` (the default): on the Rosenbrock path every
            step's (``max_steps`` slots, allocated only under reverse-mode AD: about
            ``max_steps * (n + 4) * 8`` bytes per solve, 15.6 MB for M0 at 100_000 steps), so no
            step is recomputed (M0 clutching, ros34pw2: a reverse gradient 3.9x a solve, against
            9.7x with equinox's default of ``sqrt(2 max_steps)`` checkpoints; docs/performance.md); on the
            diffrax paths diffrax's default. An int bounds the memory of vmapped reverse-mode
            solves: the backward pass then recomputes steps from the checkpoints (online
            treeverse), with the same result (the step sizes are quantised so that a replay takes
            the forward pass's steps, `epcjax.solvers._rosenbrock._quantise`).
    """

    solver: str = eqx.field(static=True, default="rodas5p")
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

    def __check_init__(self):
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {sorted(SOLVERS)}, got {self.solver!r}")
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
        if self.fixed_steps < 0 or (self.fixed_steps > 0 and self.solver not in ROSENBROCK):
            raise ValueError(f"SolverConfig.fixed_steps must be 0 or, with a Rosenbrock solver {sorted(ROSENBROCK)}, "
                             f"> 0; got {self.fixed_steps} with {self.solver!r}")  # fmt: skip
        if self.checkpoints is not None and (isinstance(self.checkpoints, bool) or not isinstance(self.checkpoints, (int, np.integer)) or self.checkpoints < 1):
            raise ValueError(f"SolverConfig.checkpoints must be None or an integer >= 1, got {self.checkpoints!r}")



def make_solver(config: SolverConfig):
    cls = SOLVERS[config.solver]
    if config.solver not in IMPLICIT:
        return cls()
    if config.root_finder == "newton":
        root = optx.Newton(rtol=config.rtol, atol=config.atol)
    elif config.root_finder == "chord":
        root = optx.Chord(rtol=config.rtol, atol=config.atol)
    else:
        root = diffrax.VeryChord(rtol=config.rtol, atol=config.atol)
    return cls(root_finder=root)


def make_adjoint(config: SolverConfig):
    return {
        "recursive": diffrax.RecursiveCheckpointAdjoint(checkpoints=config.checkpoints),
        "forward": diffrax.ForwardMode(),
        "direct": diffrax.DirectAdjoint(),
    }[config.adjoint]


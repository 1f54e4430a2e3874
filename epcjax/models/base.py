"""What every plant model provides: the seam between physics, solvers and control.

A model maps ``(t, y, u)`` to ``dy/dt`` and declares the facts a solver may use (its Jacobian's
sparsity, whether fixed steps are safe on it, whether it depends on time other than through its
input) and what a meter needs (the mass flow through each valve). The solver layer asks the model
for these; it never names a particular plant.
"""


import abc
from typing import ClassVar

import equinox as eqx
from equinox import AbstractVar
import jax
import numpy as np
from jaxtyping import Array, Float

from ..characteristic import PchipTable
from ..params import Params
from ..smoothing import Smoothing


def _arrow_blocks(pattern: np.ndarray, border: tuple[int, ...]) -> np.ndarray:
    """The ``(k, b)`` state indices of the blocks that ``pattern`` falls apart into without the
    ``border`` states (connected components, ascending); ValueError unless they are all of one
    size b <= 3 (the closed-form block inverses of `epcjax.solvers` ``linear_solver="arrow"``)."""
    n = pattern.shape[0]
    if any(not 0 <= b < n for b in border) or len(set(border)) != len(border):
        raise ValueError(f"Sparsity: border must be distinct state indices in 0..{n - 1}, got {border}")
    inner = [i for i in range(n) if i not in border]
    coupled = pattern | pattern.T
    seen, blocks = set(), []
    for i in inner:
        if i in seen:
            continue
        comp, todo = [], [i]
        while todo:
            j = todo.pop()
            if j in seen:
                continue
            seen.add(j)
            comp.append(j)
            todo += [m for m in inner if coupled[j, m] and m not in seen]
        blocks.append(sorted(comp))
    sizes = {len(b) for b in blocks}
    if len(sizes) != 1 or max(sizes) > 3:
        raise ValueError(f"Sparsity: without the border {border} the pattern falls apart into blocks of sizes "
                         f"{sorted(len(b) for b in blocks)}; an arrow structure needs equal blocks of at most 3 states")
    return np.asarray(blocks, dtype=int)


class Sparsity:
    """A known sparsity pattern of df/dy and a column colouring of it: columns of one colour
    touch disjoint rows, so one perturbed evaluation gives all their columns (Curtis-Powell-Reid).

    Attributes:
        pattern: (n, n) bool, ``pattern[r, j]``: row r depends on y_j.
        color: (n,) int, the colour of each column.
        border: optional indices of the states that couple the others (M0: the chamber and the
            piston): without them the pattern falls apart into equal blocks of at most 3 states
            (M0: the four valves), an arrow matrix whose inverse the Rosenbrock solvers can form
            block by block (``linear_solver="arrow"``); sorted, a tuple.
        blocks: (k, b) int, those blocks' state indices (None without a border).
        quadrature: the states no rate depends on (empty columns, as mass meters), sorted; the
            Rosenbrock solvers then invert W by blocks (`quadrature_inverse`).

    Hashable by value, so it can sit in a static field (e.g. of a solver).
    """

    __slots__ = ("pattern", "color", "border", "blocks", "quadrature")

    def __init__(self, pattern, color, border=None):
        pattern = np.array(pattern, dtype=bool)
        color = np.array(color, dtype=int)
        n = pattern.shape[0]
        if pattern.shape != (n, n) or color.shape != (n,):
            raise ValueError(f"Sparsity needs an (n, n) pattern and (n,) colours, got {pattern.shape} and {color.shape}")
        for c in np.unique(color):  # a valid colouring: columns of one colour share no row
            if np.any(pattern[:, color == c].sum(axis=1) > 1):
                raise ValueError(f"Sparsity: the columns of colour {int(c)} share a row, not a valid colouring")
        pattern.setflags(write=False)
        color.setflags(write=False)
        self.pattern, self.color = pattern, color
        self.quadrature = tuple(int(j) for j in np.flatnonzero(~pattern.any(axis=0)))
        self.border, self.blocks = None, None
        if border is not None:
            self.border = tuple(sorted(int(b) for b in border))
            self.blocks = _arrow_blocks(pattern, self.border)

    @property
    def n_colors(self) -> int:
        return int(self.color.max()) + 1

    def _key(self):
        return (self.pattern.shape, self.pattern.tobytes(), self.color.tobytes(), self.border)

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, Sparsity) and self._key() == other._key()

    def __repr__(self):
        return f"Sparsity(n={self.pattern.shape[0]}, nnz={int(self.pattern.sum())}, colors={self.n_colors})"

    def with_rows_like(self, like: int, n_extra: int) -> "Sparsity":
        """This pattern plus ``n_extra`` appended states whose rates depend on the others as row
        ``like`` does and on no appended state. The colouring stays valid (each new row is a copy
        of a row the colouring already separates; the new columns are empty), so the colour
        count, i.e. the finite-difference Jacobian's evaluations, stays that of this pattern."""
        n = self.pattern.shape[0]
        P = np.zeros((n + n_extra, n + n_extra), dtype=bool)
        P[:n, :n] = self.pattern
        P[n:, :n] = self.pattern[like]
        # the appended states join the border (their rows read the blocks' states)
        border = None if self.border is None else (*self.border, *range(n, n + n_extra))
        return Sparsity(P, np.concatenate([self.color, np.zeros(n_extra, dtype=int)]), border)

    def without(self, states) -> "Sparsity | None":
        """The pattern of the other states (those of ``states`` removed, the rest in order), with
        the border that remains, or ``None`` where no arrow structure remains (for the
        `quadrature_inverse`'s rest: the metered M0's meters out, M0's arrow back)."""
        if self.border is None:
            return None
        keep = np.setdiff1d(np.arange(self.pattern.shape[0]), np.asarray(states, dtype=int))
        where = {int(j): i for i, j in enumerate(keep)}
        border = tuple(where[b] for b in self.border if b in where)
        if not border:
            return None
        try:
            return Sparsity(self.pattern[np.ix_(keep, keep)], self.color[keep], border=border)
        except ValueError:  # the colouring is valid on any subset; the blocks may not be equal
            return None

    @classmethod
    def dense(cls, n: int) -> "Sparsity":
        return cls(np.ones((n, n), dtype=bool), np.arange(n))


class PlantModel(eqx.Module):
    """A plant: ``vector_field(t, y, u) -> dy/dt`` plus what solvers, meters and I/O need.

    Class attributes:
        name: ``"m0"``, ``"m1"``, ``"m2"`` (or a user model's name).
        state_names: MODEL.md's state names, in order.
        input_kind: ``"duty"`` (u = [md_sl, md_bl, md_se, md_be] in [0, 1]) or ``"mass_flow"``
            (u = sigma_v [kg/s]).
        state_scale: typical magnitude of each state, used to scale the solver's tolerances.
        fixed_steps_safe: whether fixed Rosenbrock steps (``SolverConfig(fixed_steps=N)``) are
            accurate on this plant (default True).
        depends_on_time: whether dy/dt depends on t other than through the input (default
            True, the safe answer; the package's plants are False, so the Rosenbrock stages of a
            step with a held input skip df/dt).
    """

    params: AbstractVar[Params]
    smoothing: AbstractVar[Smoothing]

    name: ClassVar[str]
    state_names: ClassVar[tuple[str, ...]]
    input_kind: ClassVar[str]
    state_scale: ClassVar[np.ndarray]
    fixed_steps_safe: ClassVar[bool] = True
    depends_on_time: ClassVar[bool] = True

    @abc.abstractmethod
    def vector_field(self, t, y: Float[Array, " n"], u) -> Float[Array, " n"]:
        """dy/dt at time ``t`` [s], state ``y`` (SI units, `state_names`), input ``u``."""

    def outputs(self, t, y, u) -> dict[str, Array]:
        """Named algebraic outputs (measured outputs, flows, temperatures) at one instant (none
        by default)."""
        return {}

    def jacobian_sparsity(self) -> Sparsity | None:
        """The structural pattern of d(vector_field)/dy with a colouring, or ``None`` (dense)."""
        return None

    def valve_mass_flows(self, t, y, u) -> Float[Array, "4"]:
        """Mass flow through each valve [sl, bl, se, be] [kg/s] (what a `Metered` plant
        integrates); a plant without per-valve flows raises NotImplementedError."""
        raise NotImplementedError(f"{type(self).__name__} does not model per-valve mass flows")

    def meter_row(self) -> int:
        """The state whose row of df/dy contains each valve flow's dependence on the states
        (the chamber's mass or pressure balance): the row a meter of the flows copies."""
        return self.state_names.index("m_ch" if "m_ch" in self.state_names else "p_ch")

    def for_fast_loop(self) -> "PlantModel":
        """The same model with its load tables precomputed for repeated evaluation
        (`PchipTable.precomputed`: identical values, no knot-slope recomputation per call)."""
        is_table = lambda x: isinstance(x, PchipTable)  # noqa: E731
        return jax.tree_util.tree_map(lambda x: x.precomputed() if is_table(x) else x, self, is_leaf=is_table)

    @property
    def n_states(self) -> int:
        return len(self.state_names)


class ValveChamberPlant(PlantModel):
    """A plant made of ``n_valves`` valve blocks of 3 states ``[i, v, x]`` (coil current [A],
    armature velocity [m/s], stroke [m]) followed by a chamber/piston block, coupled only through
    the chamber pressure (in a valve's pressure force) and the valve strokes (in the flow areas).

    What the waveform-relaxation scheme (`epcjax.solvers.split_interval`) integrates block by
    block; M0 is one (Chapter 2: four valves, (2.39) and Table 2.4 the couplings).
    """

    n_valves: ClassVar[int]

    @abc.abstractmethod
    def valve_block_rates(self, k, z, md, p_ch) -> Float[Array, "3"]:
        """d(i, v, x)/dt of valve ``k`` (may be traced) from its states ``z``, its duty ``md`` and
        the chamber pressure ``p_ch`` [Pa]: rows 3k..3k+2 of `vector_field`."""

    @abc.abstractmethod
    def chamber_block_rates(self, x_v, yc) -> tuple[Array, Float[Array, " n_valves"]]:
        """(d yc/dt, valve mass flows [kg/s]) of the chamber/piston block from the valve strokes
        ``x_v`` (n_valves,) [m] and the block's states ``yc``: the last rows of `vector_field`."""

    @property
    def chamber_pressure_index(self) -> int:
        """The index of p_ch within the chamber/piston block."""
        return self.state_names.index("p_ch") - 3 * self.n_valves


class HybridPlant(PlantModel):
    """A plant with discrete modes that an exact (hard-mode) solve integrates phase by phase
    (`epcjax.solvers.solve_hybrid`): each phase is a smooth solve with the mode fixed, ended by
    the next input switch or by `phase_condition` crossing zero.

    Host-side methods take and return numpy states; `phase_condition` is traced.
    """

    @abc.abstractmethod
    def needs_phases(self) -> bool:
        """Whether a solve of this model must run phase by phase (hard mode, mode not fixed)."""

    @abc.abstractmethod
    def start_phase(self, inputs, t, y, first: bool) -> "HybridPlant":
        """The model with the discrete mode of the phase that starts at ``t`` in state ``y``
        (``first``: the solve's first phase, no mode decided yet)."""

    @abc.abstractmethod
    def phase_condition(self, t, y, inputs) -> Float[Array, ""]:
        """Positive inside the current phase; its first down-crossing ends the phase."""

    @abc.abstractmethod
    def after_event(self, inputs, t, y) -> tuple[np.ndarray, "HybridPlant"]:
        """``(state, model)`` after an event ended a phase at ``t``: the automaton's resets."""

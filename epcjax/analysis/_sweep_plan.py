"""The plan of a sweep: its members, their chunks, the settings that identify it, and the solve
of one chunk.

The members live on the sweep's *layout*: the grid itself (``shape`` = the grid shape, one axis
per swept parameter) or a 1-d ``member`` axis for a list of members. A chunk is a rectangular
block of the layout (`block_shape`), so that every chunk is one region of each array of the
store and no two chunks share a stored chunk; all chunks are padded to one batch size, so one
compilation serves the sweep.

`Settings` (model parameter values, scenario, swept values, horizon, solver settings, chunking)
identify a sweep; its `Settings.key` is their hash, and `Settings.differences` names what differs
between two sweeps (the message of a refused resume).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import time
from collections.abc import Mapping, Sequence

import jax
import numpy as np

from .. import params as P
from ..models.base import PlantModel
from ..solvers import SolverConfig, result_message
from .sensitivity import Problem, check_names, plain_batch


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where the members of a sweep sit.

    Attributes:
        names: the swept parameter symbols (p of them).
        axes: the layout's axis names: the swept symbols of a grid, or ``("member",)``.
        coords: values along each axis (a grid's parameter values [SI]; for ``"member"``: the
            member index at each position).
        shape: the layout's shape (the grid shape, or (N,)).
        lam: the members' parameter values, (N, p) [SI], in the given order (a grid's C order).
        position: for a list of members, the member at each position of the ``member`` axis, (N,)
            (with ``sort_by`` the members are laid out sorted); None for a grid.
    """

    names: tuple[str, ...]
    axes: tuple[str, ...]
    coords: dict[str, np.ndarray]
    shape: tuple[int, ...]
    lam: np.ndarray
    position: np.ndarray | None

    @property
    def is_grid(self) -> bool:
        return self.position is None

    def members_at(self, region: tuple[slice, ...]) -> np.ndarray:
        """The flat member indices (into ``lam``) of a region of the layout, in its C order."""
        if not self.is_grid:
            return self.position[region[0]]
        ranges = [np.arange(s.start, s.stop) for s in region]
        mesh = np.meshgrid(*ranges, indexing="ij")
        return np.ravel_multi_index(tuple(m.reshape(-1) for m in mesh), self.shape)


def _finite(name: str, values: np.ndarray, what: str) -> None:
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        k = int(bad[0])
        raise ValueError(f"{what} {name!r}: values must be finite numbers, got {float(values[k])!r} at index {k}")


def make_layout(grid: Mapping[str, Sequence[float]] | None, members: Sequence[Mapping[str, float]] | None,
                sort_by: str | None = None) -> Layout:  # fmt: skip
    """The layout of a grid (axis name -> values) or of a list of members ({name: value} dicts).

    Raises ``ValueError`` unless exactly one is given, for an empty or non-1-d axis, a
    non-numeric or non-finite value, members that set different names, or a ``sort_by`` that is
    not a swept name; ``KeyError`` for an unknown symbol (`check_names`).
    """
    if (grid is None) == (members is None):
        raise ValueError("give exactly one of grid= (axis name -> values) or members= (list of dicts)")
    if grid is not None:
        names = check_names(list(grid))
        vals = []
        for n in names:
            try:
                v = np.atleast_1d(np.asarray(grid[n], dtype=float))
            except (TypeError, ValueError):
                raise ValueError(f"grid axis {n!r}: values must be numbers, got {grid[n]!r}") from None
            if v.ndim != 1 or v.size == 0:
                raise ValueError(f"grid axis {n!r} needs a non-empty 1-d list of values, got shape {v.shape}")
            _finite(n, v, "grid axis")
            vals.append(v)
        shape = tuple(v.size for v in vals)
        mesh = np.meshgrid(*vals, indexing="ij")
        lam = np.stack([m.reshape(-1) for m in mesh], axis=-1)
        layout = Layout(names, names, dict(zip(names, vals)), shape, lam, None)
    else:
        members = list(members)
        if not members:
            raise ValueError("members= is empty")
        names = check_names(list(members[0]))
        for k, m in enumerate(members):
            if set(m) != set(names):
                raise ValueError(f"member {k} sets {sorted(m)}, but member 0 sets {sorted(names)}")
        try:
            lam = np.asarray([[float(m[n]) for n in names] for m in members], dtype=float)
        except (TypeError, ValueError) as err:
            raise ValueError(f"member values must be numbers: {err}") from None
        for j, n in enumerate(names):
            _finite(n, lam[:, j], "members: parameter")
        n_members = lam.shape[0]
        position = np.arange(n_members)
        if sort_by is not None and sort_by in names:
            position = np.argsort(lam[:, names.index(sort_by)], kind="stable")
        layout = Layout(names, ("member",), {"member": position.copy()}, (n_members,), lam, position)
    if sort_by is not None and sort_by not in names:
        raise ValueError(f"sort_by must be one of the swept names {names}, got {sort_by!r}")
    return layout


def block_shape(shape: Sequence[int], budget: int, first: int | None = None) -> tuple[int, ...]:
    """The chunk block: at most ``budget`` members, filled from the last axis (axis ``first``
    last of all), each axis split into equal pieces where it does not fit."""
    b = [1] * len(shape)
    fill = [a for a in reversed(range(len(shape))) if a != first] + ([first] if first is not None else [])
    room = budget
    for a in fill:
        n = int(shape[a])
        if n <= room:
            b[a] = n
        else:
            pieces = -(-n // room)
            b[a] = -(-n // pieces)
        room //= b[a]
    return tuple(b)


def chunk_regions(layout: Layout, block: tuple[int, ...], sort_by: str | None) -> list[tuple[slice, ...]]:
    """The chunks as regions of the layout, in solve order (a grid with ``sort_by``: by the mean
    value of the sorted axis over the block, that axis outermost)."""
    edges = [[(s, min(s + b, n)) for s in range(0, n, b)] for n, b in zip(layout.shape, block)]
    axes_order = list(range(len(layout.shape)))
    if layout.is_grid and sort_by is not None:
        a = layout.axes.index(sort_by)
        vals = layout.coords[sort_by]
        edges[a] = sorted(edges[a], key=lambda e: float(np.mean(vals[e[0]:e[1]])))
        axes_order = [a] + [k for k in axes_order if k != a]
    regions = []
    for combo in itertools.product(*[edges[a] for a in axes_order]):
        by_axis = dict(zip(axes_order, combo))
        regions.append(tuple(slice(*by_axis[a]) for a in range(len(layout.shape))))
    return regions


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p if isinstance(p, bytes) else str(p).encode())
    return h.hexdigest()[:16]


def _tree_digest(tree) -> str:
    leaves = jax.tree_util.tree_leaves(tree)
    return _digest(str(jax.tree_util.tree_structure(tree)), *[np.asarray(x).tobytes() for x in leaves])


@dataclasses.dataclass(frozen=True)
class Settings:
    """What identifies a sweep, as JSON-able values (``items``) and their hash (``key``)."""

    items: dict

    @property
    def key(self) -> str:
        return hashlib.sha256(json.dumps(self.items, sort_keys=True).encode()).hexdigest()[:32]

    def differences(self, other: "Settings") -> list[str]:
        """One phrase per setting that differs (``"t1: 0.05 in the store, 0.04 here"``; digests
        as ``"the values of V_d differ"``)."""
        out = []
        for k in sorted(set(self.items) | set(other.items)):
            a, b = self.items.get(k), other.items.get(k)
            if a == b:
                continue
            if k == "swept_values" and isinstance(a, dict) and isinstance(b, dict):
                out += [f"the values of {n} differ" for n in sorted(set(a) | set(b)) if a.get(n) != b.get(n)]
            elif isinstance(a, dict) and isinstance(b, dict):
                named = [sub for sub in sorted(set(a) | set(b)) if a.get(sub) != b.get(sub)]
                if named != ["digest"]:  # the digest covers the named fields too
                    named = [sub for sub in named if sub != "digest"]
                out += [_phrase(f"{k}.{sub}", a.get(sub), b.get(sub)) for sub in named]
            elif k != "model_digest" or self.items.get("parameters") == other.items.get("parameters"):
                out.append(_phrase(k, a, b))
        return out


def _phrase(name: str, a, b) -> str:
    if name == "model_digest":
        return "the model differs (its load characteristic, smoothing or structure)"
    if name.endswith("digest"):
        return f"{name.rsplit('.', 1)[0]} settings differ (other fields than those named)"
    return f"{name}: {_show(a)} in the store, {_show(b)} here"


def _show(v) -> str:
    if isinstance(v, float):
        return f"{v:.10g}"
    return json.dumps(v) if not isinstance(v, str) else repr(v)


def model_values(model: PlantModel) -> dict[str, float]:
    """Every scalar parameter of ``model`` by symbol (the shared valve symbols: the small valve's)."""
    out = {}
    for n in P.names():
        v = np.asarray(P.get(model.params, n))
        if v.size == 1:
            out[n] = float(v)
    return out


def make_settings(model: PlantModel, scenario: str, layout: Layout, t0: float, t1: float, n_save: int,
                  config: SolverConfig, block: tuple[int, ...], sort_by: str | None) -> Settings:  # fmt: skip
    """The settings of a sweep (the model's parameter values, a digest of the rest of the model
    and of the solver configuration, the swept values by name, the horizon, the chunking)."""
    values = {n: _digest(np.ascontiguousarray(layout.lam[:, k]).tobytes()) for k, n in enumerate(layout.names)}
    return Settings({
        "model": model.name, "parameters": model_values(model), "model_digest": _tree_digest(model),
        "scenario": scenario, "axes": list(layout.axes), "shape": list(layout.shape), "swept": list(layout.names),
        "swept_values": values, "t0": float(t0), "t1": float(t1), "n_save": int(n_save),
        "solver": {"name": config.solver_name, "rtol": float(config.rtol), "atol": float(config.atol),
                   "max_steps": int(config.max_steps), "fixed_steps": int(config.fixed_steps),
                   "root_finder": config.root_finder, "digest": _tree_digest(config)},
        "chunk_block": list(block), "sort_by": sort_by,
    })  # fmt: skip


def reasons(codes: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per member: "" on success, else diffrax's message or ``"non-finite state"`` (object array)."""
    out = np.full(codes.shape, "", dtype=object)
    for k in range(codes.size):
        if codes[k] != 0:
            out[k] = f"diffrax result {int(codes[k])}: {result_message(int(codes[k])).splitlines()[0]}"
        elif not np.all(np.isfinite(y[k])):
            out[k] = "non-finite state"
    return out


def solve_chunk(problem: Problem, lam: np.ndarray, batch: int, config: SolverConfig, devices: Sequence) -> dict:
    """Solve the members ``lam`` (n, p), n <= ``batch``, in one vmapped call of ``batch`` members
    (the last member repeated, then rounded up to a multiple of the device count), sharded on its
    batch axis over ``devices``.

    Returns y (n, n_t, n_states) [SI], result_code, t_reached [s], num_steps (n,), reason (n,),
    solve_s (wall time [s] including any compilation) and devices (how many held the output).
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    n_real = lam.shape[0]
    n_dev = len(devices)
    size = -(-max(batch, n_real) // n_dev) * n_dev
    padded = np.concatenate([lam, np.repeat(lam[-1:], size - n_real, axis=0)])
    sharding = NamedSharding(Mesh(np.asarray(devices), ("batch",)), PartitionSpec("batch"))
    start = time.perf_counter()
    traj = plain_batch(problem, jax.device_put(padded, sharding), config)
    out_devices = len(traj.y.sharding.device_set)
    y = np.asarray(traj.y)[:n_real]
    codes = np.asarray(traj.result_code)[:n_real].astype(np.int64)
    res = {"y": y, "result_code": codes, "t_reached": np.asarray(traj.t_reached)[:n_real].astype(float),
           "num_steps": np.asarray(traj.num_steps)[:n_real].astype(np.int64)}  # fmt: skip
    res["solve_s"] = time.perf_counter() - start
    res["reason"] = reasons(codes, y)
    res["devices"] = out_devices
    return res

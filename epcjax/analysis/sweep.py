"""Vectorised, sharded, resumable parameter sweeps: one scenario over many parameter sets.

``sweep(model, scenario, grid={"V_d": [...], "p_amb": [...]})`` solves the scenario for every
point of the grid (or for every member of a list, ``members=[{"A_pst": ..}, ...]``) with
``jax.vmap`` over the parameter vector, in chunks of ``chunk_size`` members that bound memory.
Each chunk is sharded across ``devices`` (default: all of ``jax.devices()``) with a
`jax.sharding.NamedSharding` on its batch axis, so the same code fills every GPU of a machine, or
every host under ``jax.distributed`` (each process builds the same global chunk with
``jax.make_array_from_callback``, the results are gathered with ``process_allgather``, and
process 0 writes the files).

No work is lost: with ``out=DIR`` every finished chunk goes to ``DIR/chunks/chunk-XXXXX.npz``
(written atomically) as soon as it is done, and a rerun with the same arguments (checked by a
key over the model, the scenario, the members, the grid and the solver settings) loads those
chunks and solves only the rest. A member whose solve fails is recorded with diffrax's result
code and message (or ``"non-finite state"``) instead of aborting the sweep.

Results are labelled: `SweepResult` holds ``y`` with shape ``(*grid_shape, n_t, n_states)`` and
the grid axes named by the parameter symbols (or ``"member"`` for a list), and saves itself as
``sweep.npz`` + ``sweep.json``.

A vmapped adaptive solve runs as many steps as its slowest member. ``sort_by=NAME`` orders the
members by that parameter before chunking (results come back in grid order), so members of
similar stiffness share a chunk.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax
import numpy as np

from .. import params as P
from ..models.base import PlantModel
from .sensitivity import plain_batch, check_names, make_problem
from ..solvers import SolverConfig, result_message

MANIFEST = "manifest.json"


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """A labelled sweep.

    Attributes:
        axes: names of the leading axes (parameter symbols of a grid, or ``("member",)``).
        coords: values along each axis (for ``"member"``: the member index).
        names: the swept parameter symbols; lam: their values, shape (*shape, p) [SI].
        t: output times [s], (n_t,); y: states (*shape, n_t, n_states) [SI]; state_names.
        result_code, t_reached [s], num_steps: per member, shape (*shape).
        reason: per member, "" on success, else why the solve failed.
        meta: model, scenario, timings, chunk bookkeeping.
    """

    axes: tuple[str, ...]
    coords: dict[str, np.ndarray]
    names: tuple[str, ...]
    lam: np.ndarray
    t: np.ndarray
    y: np.ndarray
    state_names: tuple[str, ...]
    result_code: np.ndarray
    t_reached: np.ndarray
    num_steps: np.ndarray
    reason: np.ndarray
    meta: dict

    @property
    def shape(self) -> tuple[int, ...]:
        return self.result_code.shape

    @property
    def ok(self) -> np.ndarray:
        return self.reason == ""

    def failed(self) -> list[dict]:
        """One record per failed member: index, parameter values, result code, reason."""
        out = []
        for idx in zip(*np.nonzero(~self.ok)):
            out.append({"index": [int(i) for i in idx],
                        "values": {n: float(self.lam[idx][k]) for k, n in enumerate(self.names)},
                        "result_code": int(self.result_code[idx]), "reason": str(self.reason[idx]),
                        "t_reached": float(self.t_reached[idx])})  # fmt: skip
        return out

    def state(self, name: str) -> np.ndarray:
        """``y[..., name]``, shape (*shape, n_t)."""
        if name not in self.state_names:
            raise KeyError(f"no state {name!r}; states: {self.state_names}")
        return self.y[..., self.state_names.index(name)]

    def sel(self, **where: float) -> dict[str, np.ndarray]:
        """The member(s) at grid coordinates ``where`` (nearest values): t, y, result_code, reason."""
        idx: list = [slice(None)] * len(self.axes)
        for name, value in where.items():
            if name not in self.axes:
                raise KeyError(f"no axis {name!r}; axes: {self.axes}")
            a = self.axes.index(name)
            idx[a] = int(np.argmin(np.abs(np.asarray(self.coords[name], dtype=float) - value)))
        tup = tuple(idx)
        return {"t": self.t, "y": self.y[tup], "result_code": self.result_code[tup], "reason": self.reason[tup]}

    def save(self, out: str | Path) -> list[Path]:
        """``out/sweep.npz`` (arrays, axes and coordinates) and ``out/sweep.json`` (labels, failures)."""
        from ..io import write_json

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        npz = out / "sweep.npz"
        np.savez(npz, t=self.t, y=self.y, lam=self.lam, result_code=self.result_code, t_reached=self.t_reached,
                 num_steps=self.num_steps, reason=self.reason.astype(str), axes=np.asarray(self.axes),
                 names=np.asarray(self.names), state_names=np.asarray(self.state_names),
                 **{f"coord_{a}": np.asarray(v) for a, v in self.coords.items()})  # fmt: skip
        summary = {"axes": list(self.axes), "shape": list(self.shape), "names": list(self.names),
                   "coords": {a: np.asarray(v).tolist() for a, v in self.coords.items()},
                   "state_names": list(self.state_names), "y_dims": list(self.axes) + ["t", "state"],
                   "n_members": int(self.result_code.size), "n_failed": int((~self.ok).sum()),
                   "failed": self.failed(), **self.meta}  # fmt: skip
        return [npz, write_json(out / "sweep.json", summary)]


def _members_matrix(grid, members, names_hint=None):
    """(names, axes, coords, shape, lam_flat (N, p))."""
    if (grid is None) == (members is None):
        raise ValueError("give exactly one of grid= (axis name -> values) or members= (list of dicts)")
    if grid is not None:
        names = check_names(list(grid))
        vals = []
        for n in names:
            v = np.atleast_1d(np.asarray(grid[n], dtype=float))
            if v.ndim != 1 or v.size == 0:
                raise ValueError(f"grid axis {n!r} needs a non-empty 1-d list of values, got shape {v.shape}")
            vals.append(v)
        shape = tuple(v.size for v in vals)
        mesh = np.meshgrid(*vals, indexing="ij")
        lam = np.stack([m.reshape(-1) for m in mesh], axis=-1)
        return names, names, dict(zip(names, vals)), shape, lam
    members = list(members)
    if not members:
        raise ValueError("members= is empty")
    names = check_names(list(members[0]))
    for k, m in enumerate(members):
        if set(m) != set(names):
            raise ValueError(f"member {k} sets {sorted(m)}, but member 0 sets {sorted(names)}")
    lam = np.asarray([[float(m[n]) for n in names] for m in members], dtype=float)
    return names, ("member",), {"member": np.arange(len(members))}, (len(members),), lam


def validate_members(model: PlantModel, names, lam) -> None:
    """Raise ValueError naming the first member whose parameters are invalid (``lam`` (n, p) for
    ``names``; one batched check, then a search for the first bad member)."""
    try:
        P.replace(model.params, **{n: lam[:, k] for k, n in enumerate(names)})
        return
    except ValueError:
        pass
    for k in range(lam.shape[0]):
        try:
            P.replace(model.params, **{n: lam[k, j] for j, n in enumerate(names)})
        except ValueError as err:
            vals = ", ".join(f"{n}={lam[k, j]:.6g}" for j, n in enumerate(names))
            raise ValueError(f"sweep member {k} ({vals}) is invalid: {err}") from None


def _key(model, scenario, names, lam, t0, t1, n_save, config, chunk, order) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves((model, config)):
        h.update(np.asarray(leaf).tobytes())
    h.update(str(jax.tree_util.tree_structure((model, config))).encode())
    h.update(json.dumps([model.name, scenario, list(names), t0, t1, n_save, chunk]).encode())
    h.update(np.ascontiguousarray(lam).tobytes())
    h.update(np.ascontiguousarray(order).tobytes())
    return h.hexdigest()[:32]


def _reasons(codes: np.ndarray, y: np.ndarray) -> np.ndarray:
    out = np.full(codes.shape, "", dtype=object)
    for k in range(codes.size):
        if codes[k] != 0:
            out[k] = f"diffrax result {int(codes[k])}: {result_message(int(codes[k])).splitlines()[0]}"
        elif not np.all(np.isfinite(y[k])):
            out[k] = "non-finite state"
    return out


def _atomic_savez(path: Path, **arrays) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def _global_batch(lam_chunk: np.ndarray, sharding):
    """The chunk as one global array sharded on its batch axis (single- or multi-process)."""
    return jax.make_array_from_callback(lam_chunk.shape, sharding, lambda index: lam_chunk[index])


def _gather(x) -> np.ndarray:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def sweep(
    model: PlantModel,
    scenario: str,
    *,
    grid: Mapping[str, Sequence[float]] | None = None,
    members: Sequence[Mapping[str, float]] | None = None,
    t0: float | None = None,
    t1: float | None = None,
    n_save: int = 201,
    config: SolverConfig | None = None,
    chunk_size: int = 256,
    out: str | Path | None = None,
    resume: bool = True,
    devices: Sequence | None = None,
    sort_by: str | None = None,
    progress: bool = True,
) -> SweepResult:
    """Solve ``scenario`` on ``model`` for every grid point / member (see the module docstring).

    Args:
        grid: axis name -> values (a Cartesian grid; axes in the given order).
        members: a list of {name: value} dicts (all with the same names).
        t0, t1: part of the scenario [s] (default: all of it); n_save: output grid length.
        config: `SolverConfig` (default: Rodas5P, rtol = atol = 1e-6).
        chunk_size: members per vmapped call (rounded up to a multiple of the device count).
        out: directory for the chunk files and the manifest (no files without it).
        resume: reuse matching chunk files in ``out`` (a mismatching manifest raises).
        devices: the devices to shard over (default ``jax.devices()``).
        sort_by: a swept parameter to order the members by before chunking.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    if not isinstance(chunk_size, (int, np.integer)) or isinstance(chunk_size, (bool, np.bool_)) or chunk_size < 1:
        raise ValueError(f"chunk_size must be an integer >= 1, got {chunk_size!r}")
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices must list at least one device (or be None for jax.devices()), got []")
    names, axes, coords, shape, lam = _members_matrix(grid, members)
    validate_members(model, names, lam)
    config = SolverConfig() if config is None else config
    if config.adjoint != "recursive":
        config = dataclasses.replace(config, adjoint="recursive")
    problem = make_problem(model, scenario, names, t0=t0, t1=t1, n_save=n_save)
    n_members = lam.shape[0]
    n_dev = len(devices)
    chunk = -(-min(chunk_size, n_members) // n_dev) * n_dev
    if sort_by is not None:
        if sort_by not in names:
            raise ValueError(f"sort_by must be one of the swept names {names}, got {sort_by!r}")
        order = np.argsort(lam[:, names.index(sort_by)], kind="stable")
    else:
        order = np.arange(n_members)
    n_chunks = -(-n_members // chunk)
    mesh = Mesh(np.asarray(devices), ("batch",))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))

    t0v, t1v = float(problem.t0), float(problem.t1)
    key = _key(model, scenario, names, lam, t0v, t1v, n_save, config, chunk, order)
    writer = jax.process_index() == 0
    chunk_dir = None
    if out is not None:
        out = Path(out)
        chunk_dir = out / "chunks"
        manifest = out / MANIFEST
        if manifest.exists() and resume:
            old = json.loads(manifest.read_text())
            if old.get("key") != key:
                raise ValueError(
                    f"{manifest} belongs to a different sweep (key {old.get('key')} != {key}); "
                    "use another --out, or resume=False to start afresh"
                )
        if writer:
            chunk_dir.mkdir(parents=True, exist_ok=True)
            if not resume:
                for f in chunk_dir.glob("chunk-*.npz"):
                    f.unlink()
            manifest.write_text(json.dumps({"key": key, "model": model.name, "scenario": scenario,
                                            "names": list(names), "n_members": n_members, "chunk": chunk,
                                            "n_chunks": n_chunks}, indent=2) + "\n")  # fmt: skip

    n_t, n_s = int(problem.ts.shape[0]), model.n_states
    y = np.full((n_members, n_t, n_s), np.nan)
    codes = np.zeros(n_members, dtype=np.int64)
    t_reached = np.zeros(n_members)
    steps = np.zeros(n_members, dtype=np.int64)
    loaded = computed = 0
    out_devices = 0
    solve_s = 0.0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_chunks, desc=f"sweep {model.name} {scenario}", unit="chunk")
    for c in range(n_chunks):
        idx = order[c * chunk : (c + 1) * chunk]
        n_real = idx.size
        path = None if chunk_dir is None else chunk_dir / f"chunk-{c:05d}.npz"
        if path is not None and resume and path.exists():
            with np.load(path) as z:
                if np.array_equal(z["idx"], idx):
                    y[idx], codes[idx], t_reached[idx], steps[idx] = z["y"], z["result_code"], z["t_reached"], z["num_steps"]
                    loaded += 1
                    if bar is not None:
                        bar.update(1)
                    continue
        padded = np.concatenate([idx, np.repeat(idx[-1:], chunk - n_real)])
        start = time.perf_counter()
        traj = plain_batch(problem, _global_batch(lam[padded], sharding), config)
        out_devices = len(traj.y.sharding.device_set)
        yc = _gather(traj.y)[:n_real]
        cc = _gather(traj.result_code)[:n_real]
        tc = _gather(traj.t_reached)[:n_real]
        sc = _gather(traj.num_steps)[:n_real]
        solve_s += time.perf_counter() - start
        y[idx], codes[idx], t_reached[idx], steps[idx] = yc, cc, tc, sc
        computed += 1
        if path is not None and writer:
            _atomic_savez(path, idx=idx, y=yc, result_code=cc, t_reached=tc, num_steps=sc)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=int(np.sum(codes[order[: (c + 1) * chunk]] != 0)))
    if bar is not None:
        bar.close()

    reason = _reasons(codes, y)
    meta = {"model": model.name, "scenario": scenario, "t0": t0v, "t1": t1v, "n_save": n_save,
            "solver": config.solver_name, "rtol": float(config.rtol), "atol": float(config.atol),
            "devices": [str(d) for d in devices], "chunk": chunk, "n_chunks": n_chunks,
            "chunks_loaded": loaded, "chunks_computed": computed, "solve_wall_s": solve_s,
            "output_devices": out_devices,
            "key": key, "sort_by": sort_by}  # fmt: skip
    res = SweepResult(
        axes=tuple(axes), coords=coords, names=names, lam=lam.reshape(*shape, len(names)),
        t=np.asarray(problem.ts), y=y.reshape(*shape, n_t, n_s), state_names=tuple(model.state_names),
        result_code=codes.reshape(shape), t_reached=t_reached.reshape(shape), num_steps=steps.reshape(shape),
        reason=reason.reshape(shape), meta=meta,
    )  # fmt: skip
    if out is not None and writer:
        res.save(out)
    return res


def load(out: str | Path) -> SweepResult:
    """Read a `SweepResult` written by `SweepResult.save`."""
    out = Path(out)
    meta = json.loads((out / "sweep.json").read_text())
    with np.load(out / "sweep.npz", allow_pickle=False) as z:
        axes = tuple(str(a) for a in z["axes"])
        coords = {a: z[f"coord_{a}"] for a in axes}
        keep = ("model", "scenario", "t0", "t1", "n_save", "solver", "rtol", "atol", "devices", "chunk",
                "n_chunks", "chunks_loaded", "chunks_computed", "solve_wall_s", "output_devices", "key", "sort_by")  # fmt: skip
        return SweepResult(axes=axes, coords=coords, names=tuple(str(n) for n in z["names"]), lam=z["lam"],
                           t=z["t"], y=z["y"], state_names=tuple(str(s) for s in z["state_names"]),
                           result_code=z["result_code"], t_reached=z["t_reached"], num_steps=z["num_steps"],
                           reason=z["reason"].astype(object), meta={k: meta[k] for k in keep if k in meta})  # fmt: skip


def grid_from_spec(specs: Sequence[str]) -> dict[str, np.ndarray]:
    """Parse ``NAME=lo:hi:n`` (linear), ``NAME=lo:hi:n:log`` or ``NAME=v1,v2,...`` into a grid.

    Raises ``ValueError`` naming the spec for a missing ``=``, a malformed number, n < 1, a
    non-finite value, a suffix other than ``log``, a log range with lo <= 0 or hi <= 0, or an axis
    given twice (``KeyError`` for an unknown symbol, as `check_names`).
    """

    def number(spec, what, text):
        try:
            v = float(text)
        except ValueError:
            raise ValueError(f"{spec!r}: {what} must be a number, got {text.strip()!r}") from None
        if not np.isfinite(v):
            raise ValueError(f"{spec!r}: {what} must be finite, got {text.strip()!r}")
        return v

    grid: dict[str, np.ndarray] = {}
    for spec in specs:
        if "=" not in spec:
            raise ValueError(f"grid axis must look like NAME=lo:hi:n or NAME=v1,v2,..., got {spec!r}")
        name, rhs = spec.split("=", 1)
        name = name.strip()
        check_names([name])
        if name in grid:
            raise ValueError(f"{spec!r}: axis {name!r} is given twice")
        if ":" in rhs:
            parts = rhs.split(":")
            if len(parts) not in (3, 4):
                raise ValueError(f"{spec!r}: range needs lo:hi:n[:log]")
            lo, hi = number(spec, "lo", parts[0]), number(spec, "hi", parts[1])
            try:
                n = int(parts[2])
            except ValueError:
                raise ValueError(f"{spec!r}: n must be an integer >= 1, got {parts[2].strip()!r}") from None
            if n < 1:
                raise ValueError(f"{spec!r}: n must be an integer >= 1, got {n}")
            if len(parts) == 4:
                if parts[3].strip() != "log":
                    raise ValueError(f"{spec!r}: the only range suffix is ':log', got {parts[3]!r}")
                if lo <= 0 or hi <= 0:
                    raise ValueError(f"{spec!r}: a log range needs lo > 0 and hi > 0, got lo = {lo!r}, hi = {hi!r}")
                grid[name] = np.geomspace(lo, hi, n)
            else:
                grid[name] = np.linspace(lo, hi, n)
        else:
            grid[name] = np.asarray([number(spec, "each value", v) for v in rhs.split(",")])
    return grid

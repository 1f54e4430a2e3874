"""Vectorised, sharded, resumable parameter sweeps: one scenario over many parameter sets.

``sweep(model, scenario, grid={"V_d": [...], "p_amb": [...]})`` solves the scenario for every
point of the grid (or for every member of a list, ``members=[{"A_pst": ..}, ...]``) with
``jax.vmap`` over the parameter vector, in chunks of at most ``chunk_size`` members that bound
memory. A chunk is a rectangular block of the grid (filled from the last axis) or a run of the
member list; in process, each chunk is sharded across ``devices`` (default: all of
``jax.devices()``) with a `jax.sharding.NamedSharding` on its batch axis, so the same code fills
every GPU of a machine. With ``client=`` (a `distributed.Client` or a scheduler address) the
chunks are Dask tasks instead, one per chunk, each solved by a worker on its own devices: that
is how a sweep runs on more than one machine.

No work is lost: with ``out=PATH`` the results go to a Zarr store at PATH (the default format)
one chunk at a time as the chunks finish, and a per-chunk ``chunk_done`` flag, set after the
chunk's arrays, makes the store the resume state: a rerun with the same arguments (checked by a
key over the model, the scenario, the members, the horizon, the solver settings and the
chunking) solves only the chunks not done; a store of another sweep is refused with a message
naming what differs. ``format="npz"`` keeps the older layout (``PATH/chunks/chunk-XXXXX.npz``
written atomically, ``manifest.json``, ``sweep.npz`` + ``sweep.json``). A member whose solve
fails is recorded with diffrax's result code and message (or ``"non-finite state"``) instead of
aborting the sweep.

Results are labelled: `SweepResult` holds ``y`` with shape ``(*grid_shape, n_t, n_states)`` and
the grid axes named by the parameter symbols (or ``"member"`` for a list); `SweepResult.to_xarray`
is the same as an `xarray.Dataset` (one variable per state, with units), which `to_netcdf` and
`to_mat` export; `load` reads a store, a netCDF file or the NPZ layout back.

A vmapped adaptive solve runs as many steps as its slowest member. ``sort_by=NAME`` groups
members of similar NAME into chunks (a list of members is laid out sorted by NAME; a grid is
chunked in blocks that span as few values of NAME as possible, in ascending NAME), so that
members of similar stiffness share a chunk; results come back in grid (or list) order.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax
import numpy as np

from .. import params as P
from ..models.base import PlantModel
from ..compile_cache import enable_compile_cache
from ..solvers import SolverConfig
from ._sweep_dask import ChunkJob, connect, local_cluster, run_on_client
from ._sweep_plan import Layout, Settings, block_shape, chunk_regions, make_layout, make_settings, solve_chunk
from ._sweep_store import StoreMismatchError, ZarrStore, dataset, fields_from_dataset, fields_from_npz
from ._sweep_store import open_store, store_attrs, write_mat, write_netcdf
from .sensitivity import check_names, make_problem

__all__ = ["SweepResult", "sweep", "load", "grid_from_spec", "validate_members", "parameter_matrix", "check_out",
           "connect", "local_cluster", "StoreMismatchError"]
FORMATS = ("zarr", "npz")
META_KEYS = ("model", "scenario", "t0", "t1", "n_save", "solver", "rtol", "atol", "devices", "chunk", "block",
             "n_chunks", "chunks_loaded", "chunks_computed", "solve_wall_s", "wall_s", "output_devices", "key",
             "sort_by", "format", "scheduler", "workers", "settings")  # fmt: skip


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
        meta: model, scenario, solver settings, timings, chunk bookkeeping (``chunks_computed``
            solved by this call, ``chunks_loaded`` found done in the store), ``settings`` (what
            the key is made of).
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

    def _layout(self) -> Layout:
        lam = self.lam.reshape(-1, len(self.names))
        if self.axes == ("member",):
            pos = np.arange(lam.shape[0])
            return Layout(self.names, self.axes, {"member": pos}, self.shape, lam, pos)
        return Layout(self.names, self.axes, dict(self.coords), self.shape, lam, None)

    def to_xarray(self):
        """The sweep as an `xarray.Dataset`: one variable per state (dims (*axes, "t"), ``units``),
        ``result_code``, ``reason``, ``num_steps``, ``t_reached`` [s] per member; coordinates: the
        grid axes' values (or ``member`` with the swept values along it) and ``t`` [s], with units;
        attributes: model, scenario, solver settings, epcjax version, key."""
        meta = self.meta
        if "settings" in meta:
            attrs = store_attrs(self.axes, self.names, self.state_names, Settings(meta["settings"]))
        else:  # read from files written without the settings
            from .. import __version__

            attrs = {k: meta[k] for k in ("model", "scenario", "t0", "t1", "n_save", "solver", "rtol", "atol", "key")
                     if k in meta}  # fmt: skip
            attrs.update(epcjax_version=__version__, axes=" ".join(self.axes), swept=" ".join(self.names),
                         state_names=" ".join(self.state_names), sort_by=meta.get("sort_by") or "")  # fmt: skip
        arrays = {"y": self.y, "result_code": self.result_code, "reason": self.reason, "num_steps": self.num_steps,
                  "t_reached": self.t_reached}  # fmt: skip
        return dataset(self._layout(), self.state_names, self.t, arrays, attrs)

    @classmethod
    def from_xarray(cls, ds, meta: dict | None = None) -> "SweepResult":
        """The inverse of `to_xarray` (a dataset read from a store or a netCDF file); ``meta``
        adds to the meta read from its attributes."""
        fields = fields_from_dataset(ds, META_KEYS)
        fields["meta"].update(meta or {})
        return cls(**fields)

    def to_netcdf(self, path: str | Path) -> Path:
        """`to_xarray` as a netCDF-3 file (scipy's writer; integers as int32). Returns the path."""
        return write_netcdf(self.to_xarray(), path)

    def to_mat(self, path: str | Path) -> Path:
        """`to_xarray` as a MATLAB ``.mat`` file (scipy.io.savemat): one variable per state,
        per-member result and coordinate, plus the structs ``dims``, ``units`` and ``attrs``."""
        return write_mat(self.to_xarray(), path)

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
        return [npz, write_json(out / "sweep.json", self.summary())]

    def summary(self) -> dict:
        """Labels, failures and meta as JSON-able values (what ``sweep.json`` holds)."""
        return {"axes": list(self.axes), "shape": list(self.shape), "names": list(self.names),
                "coords": {a: np.asarray(v).tolist() for a, v in self.coords.items()},
                "state_names": list(self.state_names), "y_dims": list(self.axes) + ["t", "state"],
                "n_members": int(self.result_code.size), "n_failed": int((~self.ok).sum()),
                "failed": self.failed(), **self.meta}  # fmt: skip


def parameter_matrix(grid: Mapping[str, Sequence[float]] | None = None,
                     members: Sequence[Mapping[str, float]] | None = None) -> tuple[tuple[str, ...], np.ndarray]:  # fmt: skip
    """``(names, lam)`` of a grid (lam in its C order) or a member list: lam (N, p) [SI].

    Raises like `sweep`: ``ValueError`` for an empty axis, a non-numeric or non-finite value,
    members that set different names; ``KeyError`` for an unknown symbol."""
    layout = make_layout(grid, members)
    return layout.names, layout.lam


def validate_members(model: PlantModel, names, lam) -> None:
    """Raise ValueError naming the first member whose parameters are invalid (``lam`` (n, p) for
    ``names``; one batched check, then a search for the first bad member)."""
    try:
        P.replace(model.params, **{n: lam[:, k] for k, n in enumerate(names)})
        return
    except ValueError:  # the search below names the first bad member
        pass
    for k in range(lam.shape[0]):
        try:
            P.replace(model.params, **{n: lam[k, j] for j, n in enumerate(names)})
        except ValueError as err:
            vals = ", ".join(f"{n}={lam[k, j]:.6g}" for j, n in enumerate(names))
            raise ValueError(f"sweep member {k} ({vals}) is invalid: {err}") from None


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
    format: str = "zarr",
    resume: bool = True,
    devices: Sequence | None = None,
    sort_by: str | None = None,
    progress: bool = True,
    client=None,
    compile_cache: str | Path | None = None,
    connect_timeout: float = 10.0,
) -> SweepResult:
    """Solve ``scenario`` on ``model`` for every grid point / member (see the module docstring).

    Args:
        grid: axis name -> values (a Cartesian grid; axes in the given order).
        members: a list of {name: value} dicts (all with the same names).
        t0, t1: part of the scenario [s] (default: all of it); n_save: output grid length.
        config: `SolverConfig` (default: Rodas5P, rtol = atol = 1e-6).
        chunk_size: at most this many members per chunk (one vmapped call, padded to a multiple
            of the device count).
        out: the Zarr store (a directory) for ``format="zarr"``, the folder of the NPZ files for
            ``format="npz"``; nothing is written without it.
        resume: reuse the chunks done in ``out`` (a store of another sweep raises); False
            deletes them and starts afresh.
        devices: in process, the devices to shard each chunk over (default ``jax.devices()``).
        sort_by: a swept parameter to group the members by before chunking.
        client: a `distributed.Client`, or the address of a Dask scheduler
            (``"tcp://HOST:8786"``): run one task per chunk on its workers, which write their
            chunks to ``out`` (required; on a file system the client and the workers share).
        compile_cache: a folder for JAX's persistent compilation cache, used by this process and
            by every worker (a worker that starts later loads the executables from it).
        connect_timeout: how long to wait for the scheduler at an address [s].

    Raises:
        ValueError: a bad chunk size, format, device list, grid value (non-finite, invalid for its
            parameter, with the allowed range), horizon, ``out`` (a file, a folder that is not a
            sweep store), or a store of another sweep (naming what differs).
        KeyError: an unknown parameter symbol.
        ConnectionError: no scheduler answers at ``client`` within ``connect_timeout``.
        ImportError: ``client`` without dask.distributed installed (the ``cluster`` extra).
    """
    if not isinstance(chunk_size, (int, np.integer)) or isinstance(chunk_size, (bool, np.bool_)) or chunk_size < 1:
        raise ValueError(f"chunk_size must be an integer >= 1, got {chunk_size!r}")
    if format not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    if client is not None and devices is not None:
        raise ValueError("devices= is for a sweep in this process; with client= each worker uses its own devices")
    if client is None:
        devices = list(jax.devices() if devices is None else devices)
        if not devices:
            raise ValueError("devices must list at least one device (or be None for jax.devices()), got []")
    layout = make_layout(grid, members, sort_by)
    validate_members(model, layout.names, layout.lam)
    config = SolverConfig() if config is None else config
    if config.adjoint != "recursive":
        config = dataclasses.replace(config, adjoint="recursive")
    problem = make_problem(model, scenario, layout.names, t0=t0, t1=t1, n_save=n_save)
    if out is not None:
        out = check_out(out, format)
    if client is not None and out is None:
        raise ValueError("a sweep on Dask needs out=PATH (a store on a file system that the workers share)")
    if compile_cache is not None:
        compile_cache = str(Path(compile_cache).expanduser().absolute())
        if not enable_compile_cache(compile_cache):
            raise ValueError(f"compile_cache: cannot create the folder {compile_cache!r}")
    first = layout.axes.index(sort_by) if (sort_by is not None and layout.is_grid) else None
    block = block_shape(layout.shape, int(chunk_size), first)
    settings = make_settings(model, scenario, layout, float(problem.t0), float(problem.t1), n_save, config, block,
                             sort_by)  # fmt: skip
    store = None if out is None else open_store(format, out)
    if store is not None:
        store.check(settings, resume)  # a store of another sweep is refused before anything starts
    owned = False
    if client is not None:
        client, owned = connect(client, connect_timeout)
    try:
        return _run(model, scenario, layout, problem, n_save, config, block, settings, store, resume, devices,
                    sort_by, progress, client, compile_cache)  # fmt: skip
    finally:
        if owned:
            client.close()


def check_out(out: str | Path, format: str = "zarr") -> Path:
    """Raise ``ValueError`` unless ``out`` can hold a sweep in ``format``: for "zarr" a sweep
    store, a missing path or an empty folder; for "npz" a folder or a missing path. Creates nothing."""
    if format not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    if format == "zarr":
        return ZarrStore.check_path(out)
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise ValueError(f"out: {str(p)!r} exists and is not a directory")
    return p


def _run(model, scenario, layout, problem, n_save, config, block, settings, store, resume, devices, sort_by,
         progress, client, compile_cache) -> SweepResult:  # fmt: skip
    start = time.perf_counter()
    regions = chunk_regions(layout, block, sort_by)
    batch = math.prod(block)
    t0v, t1v = float(problem.t0), float(problem.t1)
    state_names = tuple(model.state_names)
    ts = np.asarray(problem.ts)
    if store is not None:
        store.open_or_create(layout, state_names, ts, settings, len(regions), block, resume)
    done = store.done() if store is not None else np.zeros(len(regions), dtype=bool)

    n_members, n_t, n_s = layout.lam.shape[0], ts.size, model.n_states
    y = np.full((n_members, n_t, n_s), np.nan)
    codes = np.full(n_members, -1, dtype=np.int64)
    t_reached = np.full(n_members, np.nan)
    steps = np.full(n_members, -1, dtype=np.int64)
    reason = np.full(n_members, "not solved", dtype=object)

    def put(idx, arrays):
        y[idx], codes[idx], t_reached[idx] = arrays["y"], arrays["result_code"], arrays["t_reached"]
        steps[idx], reason[idx] = arrays["num_steps"], arrays["reason"]

    todo, loaded = [], 0
    for c, region in enumerate(regions):
        idx = layout.members_at(region)
        arrays = store.read(c, region, idx, state_names) if done[c] else None
        if arrays is None:
            todo.append((c, region, idx))
        else:
            put(idx, arrays)
            loaded += 1
    desc = f"sweep {model.name} {scenario}"
    solve_s, out_devices, extra = 0.0, 0, {}
    if client is None:
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(regions), initial=loaded, desc=desc, unit="chunk")
        for c, region, idx in todo:
            res = solve_chunk(problem, layout.lam[idx], batch, config, devices)
            if store is not None:
                store.write(c, region, idx, res, state_names)
            put(idx, res)
            solve_s += res["solve_s"]
            out_devices = res["devices"]
            if bar is not None:
                bar.update(1)
                bar.set_postfix(failed=int(np.sum((reason != "") & (reason != "not solved"))))
        if bar is not None:
            bar.close()
        extra["devices"] = [str(d) for d in devices]
    else:
        job = ChunkJob(model=model, scenario=scenario, names=layout.names, t0=t0v, t1=t1v, n_save=n_save,
                       config=config, batch=batch, store=str(store.path.absolute()), format=store.format,
                       state_names=state_names, key=settings.key, compile_cache=compile_cache)  # fmt: skip
        ran = run_on_client(client, job, [(c, region, idx, layout.lam[idx]) for c, region, idx in todo], progress, desc)
        workers: dict[str, int] = {}
        for s in ran["summaries"]:
            solve_s += s["solve_s"]
            out_devices = max(out_devices, s["devices"])
            workers[s["worker"]] = workers.get(s["worker"], 0) + int(s["solved"])
        store.reload()  # the workers wrote to it
        for c, region, idx in todo:
            put(idx, store.read(c, region, idx, state_names))
        extra = {"scheduler": client.scheduler.address, "workers": workers,
                 "tasks": [{k: s[k] for k in ("chunk", "worker", "pid", "solved", "solve_s", "task_s", "first")}
                           for s in sorted(ran["summaries"], key=lambda s: s["chunk"])]}  # fmt: skip

    meta = {"model": model.name, "scenario": scenario, "t0": t0v, "t1": t1v, "n_save": n_save,
            "solver": config.solver_name, "rtol": float(config.rtol), "atol": float(config.atol), **extra,
            "chunk": batch, "block": list(block), "n_chunks": len(regions), "chunks_loaded": loaded,
            "chunks_computed": len(todo), "solve_wall_s": solve_s, "wall_s": time.perf_counter() - start,
            "output_devices": out_devices, "key": settings.key, "sort_by": sort_by,
            "format": None if store is None else store.format,
            "settings": settings.items}  # fmt: skip
    if layout.is_grid:
        axes, coords = layout.axes, dict(layout.coords)
    else:
        axes, coords = ("member",), {"member": np.arange(n_members)}
    shape = layout.shape
    res = SweepResult(
        axes=tuple(axes), coords=coords, names=layout.names, lam=layout.lam.reshape(*shape, len(layout.names)),
        t=ts, y=y.reshape(*shape, n_t, n_s), state_names=state_names, result_code=codes.reshape(shape),
        t_reached=t_reached.reshape(shape), num_steps=steps.reshape(shape), reason=reason.reshape(shape), meta=meta,
    )  # fmt: skip
    if store is not None and store.format == "npz":
        res.save(store.path)
    return res


def load(path: str | Path) -> SweepResult:
    """Read a sweep back: a Zarr store (or a folder holding ``sweep.zarr``, as ``epcjax sweep``
    writes), a netCDF file of `SweepResult.to_netcdf`, or the NPZ layout (``sweep.npz`` +
    ``sweep.json``). Members of a store that are not solved yet have ``result_code`` -1 and the
    reason ``"not solved"``."""
    p = Path(path)
    if p.is_dir() and not ZarrStore.is_store(p) and ZarrStore.is_store(p / "sweep.zarr"):
        p = p / "sweep.zarr"
    if ZarrStore.is_store(p):
        store = ZarrStore(p)
        done = store.done()
        return SweepResult.from_xarray(store.dataset(), {"n_chunks": int(done.size), "chunks_done": int(done.sum())})
    if p.is_file() and p.suffix == ".nc":
        import xarray as xr

        with xr.open_dataset(p, engine="scipy") as ds:
            return SweepResult.from_xarray(ds.load())
    if (p / "sweep.npz").is_file():
        return SweepResult(**fields_from_npz(p, META_KEYS))
    raise FileNotFoundError(f"no sweep at {str(p)!r}: expected a Zarr store, a folder with sweep.zarr or "
                            "sweep.npz + sweep.json, or a .nc file")  # fmt: skip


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

"""Where a sweep's results live: a Zarr store (the default), today's NPZ files, and the labelled
`xarray.Dataset` both are read into; netCDF and MATLAB exports.

The Zarr store (format 3) is the dataset on disk plus its resume state:

* one array per state, dims (*axes, "t"), ``units`` [SI] and ``long_name`` attributes;
  ``result_code`` (-1 until solved), ``reason``, ``num_steps`` (-1 until solved) and
  ``t_reached`` [s] per member; the axes' values (grid) or the member index with the swept values
  as coordinates along ``member`` (a list of members), ``t`` [s];
* ``chunk_done`` (dim ``chunk``), set for a chunk after all its arrays are written;
* the attributes: model, scenario, horizon, solver settings, epcjax version, the sweep's key
  and, as JSON, the settings the key is made of (``sweep_settings``).

The arrays are chunked by the sweep's chunk blocks, so every sweep chunk is one stored chunk of
each array: writers of different sweep chunks (Dask workers) never touch the same file, and a
writer killed mid-chunk leaves only that chunk's files half-written, with its ``chunk_done``
unset. The metadata is written once, when the store is created (consolidated).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import warnings
from pathlib import Path

import numpy as np

from .. import params as P
from ._sweep_plan import Layout, Settings, reasons


class StoreMismatchError(ValueError):
    """The store at ``out`` holds another sweep; the message names what differs."""


FORMAT = "epcjax-sweep-1"  # the store's `epcjax_sweep` attribute
RESULT_VARS = ("result_code", "reason", "num_steps", "t_reached")

_STATE_LABELS = {  # name pattern -> (units, long name)
    r"i_(\w+)": ("A", "coil current of valve {}"), r"v_(s[le]|b[le])": ("m/s", "armature velocity of valve {}"),
    r"x_(s[le]|b[le])": ("m", "armature stroke of valve {}"), r"m_ch": ("kg", "chamber gas mass"),
    r"p_ch": ("Pa", "chamber pressure"), r"v_pst": ("m/s", "piston velocity"), r"x_pst": ("m", "piston stroke"),
    r"mass_(\w+)": ("kg", "mass through valve {} since t0"),
}  # fmt: skip


def as_strings(values) -> np.ndarray:
    """An array of text (numpy strings, bytes, objects) as an object array of ``str``."""
    arr = np.asarray(values, dtype=object)
    out = np.empty(arr.shape, dtype=object)
    for i, v in np.ndenumerate(arr):
        out[i] = v.decode() if isinstance(v, bytes) else str(v)
    return out


def state_label(name: str) -> tuple[str, str]:
    """(units, long name) of a state (MODEL.md names; ``("1", name)`` for an unknown one)."""
    for pattern, (units, long_name) in _STATE_LABELS.items():
        m = re.fullmatch(pattern, name)
        if m:
            return units, long_name.format(*m.groups())
    return "1", name


def store_attrs(axes, names, state_names, settings: Settings, extra: dict | None = None) -> dict:
    """The dataset attributes of a sweep (strings and numbers only, so that netCDF-3 takes them)."""
    from .. import __version__

    items = settings.items
    return {"epcjax_sweep": FORMAT, "epcjax_version": __version__, "model": items["model"],
            "scenario": items["scenario"], "t0": items["t0"], "t1": items["t1"], "n_save": items["n_save"],
            "solver": items["solver"]["name"], "rtol": items["solver"]["rtol"], "atol": items["solver"]["atol"],
            "max_steps": items["solver"]["max_steps"], "sort_by": items["sort_by"] or "",
            "axes": " ".join(axes), "swept": " ".join(names), "state_names": " ".join(state_names),
            "key": settings.key, "sweep_settings": json.dumps(items, sort_keys=True), **(extra or {})}  # fmt: skip


def _variables(layout: Layout, state_names, n_t: int) -> dict:
    """name -> (dims, dtype, fill value, attrs) of the per-member arrays."""
    dims = tuple(layout.axes)
    coords = {} if layout.is_grid else {"coordinates": " ".join(layout.names)}
    out = {}
    for s in state_names:
        units, long_name = state_label(s)
        out[s] = (dims + ("t",), "f8", np.nan, {"units": units, "long_name": long_name, **coords})
    code = "diffrax result code (0: success, -1: not solved yet)"
    out["result_code"] = (dims, "i8", -1, {"long_name": code, **coords})
    out["reason"] = (dims, str, "", {"long_name": "why the solve failed ('' on success)", **coords})
    out["num_steps"] = (dims, "i8", -1, {"long_name": "solver steps taken", **coords})
    out["t_reached"] = (dims, "f8", np.nan, {"units": "s", "long_name": "time the solve reached", **coords})
    return out


def _coordinates(layout: Layout, t: np.ndarray) -> dict:
    """name -> (dims, values, attrs) of the coordinates."""
    out = {"t": (("t",), np.asarray(t, dtype=float), {"units": "s", "long_name": "time"})}
    if layout.is_grid:
        for n in layout.names:
            values = np.asarray(layout.coords[n], dtype=float)
            out[n] = ((n,), values, {"units": P.UNITS.get(n, "1"), "long_name": n})
    else:
        pos = layout.position
        out["member"] = (("member",), pos.astype(np.int64), {"long_name": "member index"})
        for k, n in enumerate(layout.names):
            out[n] = (("member",), layout.lam[pos, k], {"units": P.UNITS.get(n, "1"), "long_name": n})
    return out


def dataset(layout: Layout, state_names, t, arrays: dict, attrs: dict):
    """An `xarray.Dataset` of a sweep: ``arrays`` holds y (*shape, n_t, n_states) [SI] and the per-
    member result_code, reason, num_steps, t_reached (*shape), laid out like ``layout``."""
    import xarray as xr

    spec = _variables(layout, state_names, len(t))
    data = {}
    for k, s in enumerate(state_names):
        dims, _, _, var_attrs = spec[s]
        data[s] = (dims, np.asarray(arrays["y"])[..., k], {a: v for a, v in var_attrs.items() if a != "coordinates"})
    for name in RESULT_VARS:
        dims, dtype, _, var_attrs = spec[name]
        values = as_strings(arrays[name]) if dtype is str else np.asarray(arrays[name]).astype(dtype)
        data[name] = (dims, values, {a: v for a, v in var_attrs.items() if a != "coordinates"})
    coords = {n: (d, v, a) for n, (d, v, a) in _coordinates(layout, t).items()}
    return xr.Dataset(data, coords=coords, attrs=attrs)


class ZarrStore:
    """A sweep's Zarr store at ``path`` (see the module docstring)."""

    format = "zarr"

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._g = None  # the open zarr group
        self._all = None  # every array, as `read` loaded it

    # ------------------------------------------------------------------ creation and checks
    @staticmethod
    def check_path(path: str | os.PathLike) -> Path:
        """Raise ``ValueError`` unless ``path`` is a sweep store, or missing, or an empty folder."""
        p = Path(path)
        if p.exists() and not p.is_dir():
            raise ValueError(f"out: {str(p)!r} exists and is not a directory (a Zarr store is a directory)")
        if p.is_dir() and any(p.iterdir()) and not ZarrStore.is_store(p):
            raise ValueError(f"out: {str(p)!r} is a non-empty directory that is not a sweep store; give a new path")
        for parent in p.absolute().parents:
            if parent.exists():
                if not parent.is_dir():
                    raise ValueError(f"out: cannot create {str(p)!r}: {str(parent)!r} is not a directory")
                break
        return p

    @staticmethod
    def is_store(path: str | os.PathLike) -> bool:
        meta = Path(path) / "zarr.json"
        if not meta.is_file():
            return False
        try:
            return json.loads(meta.read_text()).get("attributes", {}).get("epcjax_sweep") == FORMAT
        except (OSError, ValueError):
            return False

    def settings(self) -> Settings | None:
        if not self.is_store(self.path):
            return None
        attrs = json.loads((self.path / "zarr.json").read_text())["attributes"]
        return Settings(json.loads(attrs["sweep_settings"]))

    def check(self, settings: Settings, resume: bool) -> bool:
        """True where the store holds this sweep (and ``resume``); raises `StoreMismatchError`
        naming what differs where it holds another one and ``resume``; False otherwise."""
        self.check_path(self.path)
        old = self.settings()
        if old is None or not resume:
            return False
        if old.key == settings.key:
            return True
        diff = old.differences(settings) or ["the key"]
        raise StoreMismatchError(f"{str(self.path)!r} holds a different sweep ({'; '.join(diff)}); use another "
                                 "out, or resume=False (--no-resume) to start afresh")  # fmt: skip

    def open_or_create(self, layout: Layout, state_names, t, settings: Settings, n_chunks: int, block, resume: bool):
        """Create the store (all arrays at full shape, nothing solved), or with ``resume`` reuse a
        store of the same sweep (`check`)."""
        import zarr

        if self.check(settings, resume):
            return self
        old = self.settings()
        if old is not None or (self.path.is_dir() and not any(self.path.iterdir())):
            shutil.rmtree(self.path)
        staging = self.path.with_name(f".{self.path.name}.creating")
        shutil.rmtree(staging, ignore_errors=True)
        g = zarr.open_group(str(staging), mode="w", zarr_format=3)
        for name, (dims, values, attrs) in _coordinates(layout, t).items():
            a = g.create_array(name, shape=values.shape, chunks=values.shape, dtype=values.dtype,
                               dimension_names=dims, attributes=attrs)  # fmt: skip
            a[...] = values
        n_t = len(t)
        for name, (dims, dtype, fill, attrs) in _variables(layout, state_names, n_t).items():
            shape = tuple(layout.shape) + ((n_t,) if dims[-1] == "t" else ())
            chunks = tuple(block) + ((n_t,) if dims[-1] == "t" else ())
            g.create_array(name, shape=shape, chunks=chunks, dtype=dtype, fill_value=fill, dimension_names=dims,
                           attributes=attrs)  # fmt: skip
        g.create_array("chunk_done", shape=(n_chunks,), chunks=(1,), dtype=bool, fill_value=False,
                       dimension_names=("chunk",), attributes={"long_name": "chunk solved and written"})  # fmt: skip
        g.attrs.update(store_attrs(layout.axes, layout.names, state_names, settings, {"n_chunks": n_chunks}))
        with warnings.catch_warnings():  # consolidated metadata is a zarr-python extension of format 3
            warnings.simplefilter("ignore")
            zarr.consolidate_metadata(str(staging))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, self.path)
        self._g = self._all = None  # a new store: nothing of an earlier one is kept open
        return self

    # ------------------------------------------------------------------ chunks
    def _group(self):
        import zarr

        if self._g is None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self._g = zarr.open_group(str(self.path), mode="r+", use_consolidated=True)
        return self._g

    def done(self) -> np.ndarray:
        """Per chunk: solved and written (bool, (n_chunks,))."""
        return np.asarray(self._group()["chunk_done"][...], dtype=bool)

    def is_done(self, c: int) -> bool:
        return bool(self._group()["chunk_done"][c])

    def write(self, c: int, region: tuple[slice, ...], idx, arrays: dict, state_names) -> None:
        """Write chunk ``c`` (its region of every array; ``arrays`` as `solve_chunk` returns them,
        flattened in the region's C order), then mark it done. Idempotent."""
        g = self._group()
        shape = tuple(s.stop - s.start for s in region)
        y = np.asarray(arrays["y"]).reshape(*shape, *np.asarray(arrays["y"]).shape[1:])
        for k, s in enumerate(state_names):
            g[s][region] = y[..., k]
        for name in RESULT_VARS:
            v = np.asarray(arrays[name]).reshape(shape)
            g[name][region] = np.asarray(as_strings(v), dtype=str) if name == "reason" else v
        g["chunk_done"][c] = True
        self._all = None

    def read(self, c: int, region: tuple[slice, ...], idx, state_names) -> dict:
        """The arrays of chunk ``c`` (a region), flattened like `write` takes them. The first read
        loads every array whole (one read per array, kept until the next `write` or `reload`)."""
        if self._all is None:
            g = self._group()
            self._all = {"y": np.stack([np.asarray(g[s][...]) for s in state_names], axis=-1)}
            for name in RESULT_VARS:
                self._all[name] = np.asarray(g[name][...])
        n = int(np.prod([s.stop - s.start for s in region]))
        out = {"y": self._all["y"][region].reshape(n, *self._all["y"].shape[-2:])}
        for name in RESULT_VARS:
            v = self._all[name][region].reshape(n)
            out[name] = as_strings(v) if name == "reason" else v
        return out

    def reload(self) -> None:
        """Forget what `read` loaded (after other processes wrote to the store)."""
        self._all = None

    def dataset(self):
        """The store as an `xarray.Dataset` (loaded; without ``chunk_done``)."""
        import xarray as xr

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = xr.open_dataset(str(self.path), engine="zarr", chunks=None, consolidated=True)
        return ds.drop_vars("chunk_done").load()


class NpzStore:
    """Today's files: ``DIR/chunks/chunk-XXXXX.npz`` (written atomically), ``DIR/manifest.json``
    (the key and its settings); `SweepResult.save` writes ``sweep.npz`` + ``sweep.json``."""

    MANIFEST = "manifest.json"
    format = "npz"

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    def check(self, settings: Settings, resume: bool) -> bool:
        """As `ZarrStore.check`, on ``manifest.json``."""
        p = self.path
        if p.exists() and not p.is_dir():
            raise ValueError(f"out: {str(p)!r} exists and is not a directory")
        manifest = p / self.MANIFEST
        if not (manifest.exists() and resume):
            return False
        old = json.loads(manifest.read_text())
        if old.get("key") == settings.key:
            return True
        diff = Settings(old["settings"]).differences(settings) if "settings" in old else []
        raise StoreMismatchError(f"{str(manifest)!r} belongs to a different sweep "
                                 f"({'; '.join(diff) or 'key ' + str(old.get('key'))}); use another out, "
                                 "or resume=False (--no-resume) to start afresh")  # fmt: skip

    def open_or_create(self, layout: Layout, state_names, t, settings: Settings, n_chunks: int, block, resume: bool):
        p = self.path
        self.check(settings, resume)
        chunk_dir = p / "chunks"
        chunk_dir.mkdir(parents=True, exist_ok=True)
        if not resume:
            for f in chunk_dir.glob("chunk-*.npz"):
                f.unlink()
        (p / self.MANIFEST).write_text(json.dumps({"key": settings.key, "model": settings.items["model"],
                                                   "scenario": settings.items["scenario"], "names": list(layout.names),
                                                   "n_members": int(layout.lam.shape[0]), "n_chunks": n_chunks,
                                                   "settings": settings.items}, indent=2) + "\n")  # fmt: skip
        return self

    def reload(self) -> None:
        """Nothing is kept in memory: a no-op."""

    def _file(self, c: int) -> Path:
        return self.path / "chunks" / f"chunk-{c:05d}.npz"

    def done(self) -> np.ndarray:
        n = json.loads((self.path / self.MANIFEST).read_text())["n_chunks"]
        return np.asarray([self._file(c).exists() for c in range(n)], dtype=bool)

    def is_done(self, c: int) -> bool:
        return self._file(c).exists()

    def write(self, c: int, region, idx: np.ndarray, arrays: dict, state_names) -> None:
        path = self._file(c)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, idx=idx, y=arrays["y"], result_code=arrays["result_code"], t_reached=arrays["t_reached"],
                 num_steps=arrays["num_steps"])  # fmt: skip
        os.replace(tmp, path)

    def read(self, c: int, region, idx: np.ndarray, state_names) -> dict | None:
        """The arrays of chunk ``c``, or None where its file holds other members."""
        with np.load(self._file(c)) as z:
            if not np.array_equal(z["idx"], idx):
                return None
            out = {k: z[k] for k in ("y", "result_code", "t_reached", "num_steps")}
        out["reason"] = reasons(out["result_code"], out["y"])
        return out


def fields_from_dataset(ds, meta_keys) -> dict:
    """The fields of a `SweepResult` from a dataset of `dataset` (read from a store or a netCDF
    file): a member list back in its given order, unsolved members (result code -1) with the
    reason "not solved"; ``meta`` from the attributes named in ``meta_keys`` and the settings."""
    attrs = ds.attrs
    axes = tuple(str(attrs["axes"]).split())
    names = tuple(str(attrs["swept"]).split())
    states = tuple(str(attrs["state_names"]).split())
    if axes == ("member",):
        ds = ds.sortby("member")
        lam = np.stack([np.asarray(ds[n].values, dtype=float) for n in names], axis=-1)
        coords = {"member": np.asarray(ds["member"].values)}
    else:
        coords = {a: np.asarray(ds[a].values, dtype=float) for a in axes}
        lam = np.stack(np.meshgrid(*[coords[n] for n in names], indexing="ij"), axis=-1)
    y = np.stack([ds[s].transpose(*axes, "t").values for s in states], axis=-1)
    per = {n: ds[n].transpose(*axes).values for n in RESULT_VARS}
    meta = {k: (v.item() if hasattr(v, "item") else v) for k, v in attrs.items() if k in meta_keys}
    meta["sort_by"] = attrs.get("sort_by") or None
    if "sweep_settings" in attrs:
        meta["settings"] = json.loads(attrs["sweep_settings"])
    codes = per["result_code"].astype(np.int64)
    reason = np.where(codes == -1, "not solved", as_strings(per["reason"])).astype(object)
    return {"axes": axes, "coords": coords, "names": names, "lam": lam, "t": np.asarray(ds["t"].values), "y": y,
            "state_names": states, "result_code": codes, "t_reached": per["t_reached"].astype(float),
            "num_steps": per["num_steps"].astype(np.int64), "reason": reason, "meta": meta}  # fmt: skip


def fields_from_npz(out: Path, meta_keys) -> dict:
    """The fields of a `SweepResult` from ``out/sweep.npz`` + ``out/sweep.json``."""
    meta = json.loads((out / "sweep.json").read_text())
    with np.load(out / "sweep.npz", allow_pickle=False) as z:
        axes = tuple(str(a) for a in z["axes"])
        return {"axes": axes, "coords": {a: z[f"coord_{a}"] for a in axes}, "names": tuple(str(n) for n in z["names"]),
                "lam": z["lam"], "t": z["t"], "y": z["y"], "state_names": tuple(str(s) for s in z["state_names"]),
                "result_code": z["result_code"], "t_reached": z["t_reached"], "num_steps": z["num_steps"],
                "reason": z["reason"].astype(object), "meta": {k: meta[k] for k in meta_keys if k in meta}}  # fmt: skip


def open_store(format: str, path: str | os.PathLike):
    """The store of a sweep in ``format`` ("zarr" or "npz") at ``path``."""
    return {"zarr": ZarrStore, "npz": NpzStore}[format](path)


def write_netcdf(ds, path: str | os.PathLike) -> Path:
    """``ds`` as a netCDF-3 file (scipy's writer: no extra dependency); integers are stored as
    int32 and the strings as character arrays."""
    try:
        import scipy.io  # noqa: F401
    except ImportError as err:
        raise ImportError("netCDF export needs scipy: pip install scipy") from err
    path = Path(path)
    out = ds.copy()
    out["reason"] = out["reason"].astype(object)
    for name in ("result_code", "num_steps"):
        out[name] = out[name].astype(np.int32)
    out.to_netcdf(path, engine="scipy", format="NETCDF3_64BIT")
    return path


def write_mat(ds, path: str | os.PathLike) -> Path:
    """``ds`` as a MATLAB file (scipy.io.savemat): one variable per data variable and coordinate,
    ``dims`` (variable -> its dimension names), ``units`` (variable -> units) and ``attrs``
    (structs)."""
    try:
        from scipy.io import savemat
    except ImportError as err:
        raise ImportError("MATLAB export needs scipy: pip install scipy") from err
    path = Path(path)
    out, dims, units = {}, {}, {}
    for name, var in {**ds.coords, **ds.data_vars}.items():
        values = var.values
        out[str(name)] = values.astype(object) if values.dtype.kind in "OUT" else values
        dims[str(name)] = np.asarray(var.dims, dtype=object)
        if "units" in var.attrs:
            units[str(name)] = var.attrs["units"]
    out["dims"], out["units"] = dims, units
    out["attrs"] = {k: v for k, v in ds.attrs.items()}
    savemat(path, out, long_field_names=True, do_compression=True)
    return path

"""Writing results: trajectories as NPZ + CSV (named columns, SI units), summaries as JSON."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np


def trajectory_columns(traj, extra: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """``{"t": ..., <state names>: ..., <extra outputs>: ...}`` as 1-d numpy arrays."""
    cols = {"t": np.asarray(traj.t)}
    y = np.asarray(traj.y)
    for k, name in enumerate(traj.state_names):
        cols[name] = y[:, k]
    for name, v in (extra or {}).items():
        cols[name] = np.asarray(v)
    return cols


def write_columns(stem: str | Path, cols: Mapping[str, np.ndarray]) -> list[Path]:
    """Write ``stem.npz`` (one array per column, plus ``columns``) and ``stem.csv``."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    names = list(cols)
    npz = stem.with_suffix(".npz")
    np.savez(npz, columns=np.asarray(names), **{k: np.asarray(v) for k, v in cols.items()})
    csv = stem.with_suffix(".csv")
    data = np.column_stack([np.asarray(cols[k], dtype=float) for k in names])
    np.savetxt(csv, data, delimiter=",", header=",".join(names), comments="", fmt="%.10g")
    return [npz, csv]


def json_ready(obj):
    """``obj`` as strict JSON data (RFC 8259 has no NaN or Infinity): numpy and JAX scalars and
    arrays as Python numbers and lists, mapping keys as ``str``, and every non-finite float (an
    index that is undefined, a score not computed yet) as None. Other objects are left as they
    are (``json.dumps``' ``default`` decides)."""
    if isinstance(obj, Mapping):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray) or (hasattr(obj, "item") and getattr(obj, "shape", None) is not None):
        obj = np.asarray(obj)
        return json_ready(obj.tolist()) if obj.ndim else json_ready(obj.item())
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def dumps(obj, indent: int | None = 2, default=None) -> str:
    """Strict JSON text of ``obj`` (`json_ready`); ``default`` as `json.dumps`'."""
    return json.dumps(json_ready(obj), indent=indent, default=default, allow_nan=False)


def write_json(path: str | Path, obj) -> Path:
    """Write ``obj`` to ``path`` as strict JSON (`dumps`), creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps(obj) + "\n")
    return path

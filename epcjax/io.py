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


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if hasattr(obj, "item") and getattr(obj, "shape", None) == ():
        return obj.item()
    return obj


def write_json(path: str | Path, obj) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(obj), indent=2) + "\n")
    return path

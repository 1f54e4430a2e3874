"""Helpers shared by the trainers and the reports of `training`: argument checks (raised before
anything compiles), CSV training logs and JSON encoding of results and metadata."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np


def check_int(name: str, value, lo: int) -> None:
    """Raise ValueError unless ``value`` is an integer (not a bool) >= ``lo``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")


def check_real(name: str, value, positive: bool) -> None:
    """Raise ValueError unless ``value`` is a finite real number (not a bool) > 0 (``positive``)
    or >= 0."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    ok = ok and bool(np.isfinite(value)) and (value > 0 if positive else value >= 0)
    if not ok:
        raise ValueError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}")


def write_csv(path: Path, rows: list[dict]) -> None:
    """Write ``rows`` (dicts with the keys of the first row) to ``path`` as CSV with a header."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def jsonable(kw: dict) -> dict:
    """``kw`` with every value that is not a JSON scalar (int, float, str, bool, None) replaced
    by its ``repr`` (env keywords in a checkpoint's metadata: e.g. a `SolverConfig`)."""
    return {k: (v if isinstance(v, (int, float, str, bool, type(None))) else repr(v)) for k, v in kw.items()}


def json_default(o):
    """``default=`` of `json.dumps`: numpy scalars as Python numbers, arrays as lists, anything
    else as ``str``."""
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)

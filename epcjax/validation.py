"""Input validation shared by the parameter, input and scenario constructors.

Checks run on concrete values only: inside ``jit``/``vmap``/``grad`` the leaves are tracers and
are passed through unchecked (they were checked when the concrete pytree was built).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array


def as_float_array(x) -> Array:
    """``x`` as a JAX array of the default float dtype (float64 under epcjax): the converter of
    the parameter, input and characteristic fields."""
    return jnp.asarray(x, dtype=float)


def is_concrete(value) -> bool:
    """True unless ``value`` is (or contains) a JAX tracer."""
    leaves = jax.tree_util.tree_leaves(value)
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


def _as_array(value):
    return np.asarray(value, dtype=float)


def _fmt(v: np.ndarray) -> str:
    return repr(float(v.reshape(-1)[0])) if v.size == 1 else np.array2string(v, threshold=8)


def check_finite(owner: str, name: str, value) -> None:
    if not is_concrete(value):
        return
    v = _as_array(value)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{owner}.{name} must be finite, got {_fmt(v)}")


def check_positive(owner: str, name: str, value, unit: str = "") -> None:
    """Raise ``ValueError`` naming ``owner.name`` unless every entry is finite and > 0."""
    if not is_concrete(value):
        return
    check_finite(owner, name, value)
    v = _as_array(value)
    if not np.all(v > 0):
        u = f" {unit}" if unit else ""
        raise ValueError(f"{owner}.{name} must be > 0{u}, got {_fmt(v)}")


def check_nonnegative(owner: str, name: str, value, unit: str = "") -> None:
    if not is_concrete(value):
        return
    check_finite(owner, name, value)
    v = _as_array(value)
    if not np.all(v >= 0):
        u = f" {unit}" if unit else ""
        raise ValueError(f"{owner}.{name} must be >= 0{u}, got {_fmt(v)}")


def check_range(owner: str, name: str, value, lo: float, hi: float, *, lo_open=False, hi_open=False) -> None:
    """Raise unless ``lo <= value <= hi`` (open ends where asked)."""
    if not is_concrete(value):
        return
    check_finite(owner, name, value)
    v = _as_array(value)
    ok_lo = v > lo if lo_open else v >= lo
    ok_hi = v < hi if hi_open else v <= hi
    if not (np.all(ok_lo) and np.all(ok_hi)):
        lb = "(" if lo_open else "["
        rb = ")" if hi_open else "]"
        raise ValueError(f"{owner}.{name} must lie in {lb}{lo}, {hi}{rb}, got {_fmt(v)}")

"""`epcjax.io`: strict JSON for every result file (RFC 8259 has no NaN or Infinity)."""

from __future__ import annotations

import json
import math

import jax.numpy as jnp
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from epcjax.io import dumps, json_ready, write_json

_leaf = st.one_of(st.floats(), st.sampled_from([math.nan, math.inf, -math.inf]), st.integers(-(10**6), 10**6),
                  st.booleans(), st.none(), st.text(max_size=4))  # fmt: skip
_tree = st.recursive(
    _leaf, lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=4), kids, max_size=4),
    max_leaves=20,
)


def _expected(obj):
    """The tree with every non-finite float as None, written independently of `json_ready`."""
    if isinstance(obj, dict):
        return {k: _expected(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_expected(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _strict_loads(text):
    def refuse(c):
        raise AssertionError(f"not strict JSON: {c}")

    return json.loads(text, parse_constant=refuse)


@given(_tree)
def test_any_tree_is_written_as_strict_json_and_reads_back(tree):
    assert _strict_loads(dumps(tree)) == _expected(tree)


def test_numpy_and_jax_values_become_json_numbers():
    obj = {"a": np.float32(1.5), "b": np.int64(3), "c": np.array([[1.0, np.nan], [np.inf, -2.0]]),
           "d": jnp.asarray(2.0), "e": jnp.asarray([np.nan, 1.0]), "f": np.bool_(True),
           7: (np.float64(-np.inf),)}  # fmt: skip
    got = _strict_loads(dumps(obj))
    assert got == {"a": 1.5, "b": 3, "c": [[1.0, None], [None, -2.0]], "d": 2.0, "e": [None, 1.0], "f": True,
                   "7": [None]}  # fmt: skip
    assert json_ready(np.float64(np.nan)) is None


def test_write_json_writes_null_for_nan(tmp_path):
    p = write_json(tmp_path / "sub" / "x.json", {"chi": float("nan"), "ok": [1.0]})
    assert _strict_loads(p.read_text()) == {"chi": None, "ok": [1.0]}

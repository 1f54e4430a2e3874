"""``jit``: `jax.jit` with the CPU compiler options of `epcjax.solve` (XLA's elemental emitters
instead of the fusion emitters: about half the compile time of the env step on the 2-core
machine, the same run time; measured in docs/rl.md). Compile time dominates short runs here."""

from __future__ import annotations

import jax

from epcjax.solve import _CPU_COMPILER_OPTIONS as CPU_OPTIONS  # one table for the package


def jit(fn, **kw):
    """`jax.jit(fn, **kw)` plus `CPU_OPTIONS` on the CPU backend."""
    if jax.default_backend() == "cpu":
        kw.setdefault("compiler_options", CPU_OPTIONS)
    return jax.jit(fn, **kw)

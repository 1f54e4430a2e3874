"""``jit``: `jax.jit` with the CPU compiler options of the solver layer (XLA's elemental emitters
instead of the fusion emitters: about half the compile time of the env step at the same run
time, docs/rl.md). Compile time dominates short runs."""

from __future__ import annotations

import jax

from epcjax.solvers import CPU_COMPILER_OPTIONS as CPU_OPTIONS  # one table for the package


# XLA's backend (LLVM) optimisation at level 1 without its expensive passes: a shorter compile at
# slower steps, for short runs whose time is mostly compilation (``fast_compile=True`` of
# `training.apg.train_apg`, `training.ppo.train_ppo`, the tests; docs/rl.md has the figures).
# Not level 0: at level 0 XLA's CPU code reports solver failures that the same program at any
# other level does not (M1 env rollouts truncated at their 7th step; tests/envs/test_env_jit.py).
FAST_COMPILE_OPTIONS = {"xla_backend_optimization_level": 1, "xla_llvm_disable_expensive_passes": True}


def jit(fn, fast_compile: bool = False, **kw):
    """`jax.jit(fn, **kw)` plus `CPU_OPTIONS` (and `FAST_COMPILE_OPTIONS` with
    ``fast_compile``) on the CPU backend."""
    if jax.default_backend() == "cpu":
        kw.setdefault("compiler_options", CPU_OPTIONS | (FAST_COMPILE_OPTIONS if fast_compile else {}))
    return jax.jit(fn, **kw)

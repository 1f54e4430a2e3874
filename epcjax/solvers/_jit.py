"""`equinox.filter_jit` semantics with XLA compiler options (the solves' CPU compile-time lever)."""

from __future__ import annotations

import importlib

import equinox as eqx
import jax


class FilterJit:
    """`equinox.filter_jit` semantics (arrays traced, everything else static and hashed), on a
    ``jax.jit`` that takes compiler options: on the CPU the diffrax solves (Kvaerno, the hybrid
    hard mode) compile with XLA's elemental emitters (``xla_cpu_use_fusion_emitters=False``),
    which halves their compile time at the same run time, while the Rosenbrock fast path keeps
    XLA's default fusion emitters, which run it ~1.5x faster (M0 clutching, Rodas5P: 0.052 against
    0.077 s, compile 3.0 against 1.6 s; bench/compile_time.py). ``options`` is a dict or a
    function of the call's arguments returning one. Inside an outer ``jit`` it inlines like any
    jitted function.

    Fails safe: whether the call is top-level (JAX allows compiler options only there) is asked
    of a private JAX function (``jax._src.core.trace_state_clean``); if that is missing or
    raises, the options are not used. If JAX or XLA rejects the options anyway (a nested call
    misclassified, an option a later XLA no longer knows), the call is repeated without them and
    they are switched off for this object (``options_disabled``). tests/test_fastpath.py covers
    all three paths."""

    def __init__(self, fn, options: dict | None = None):
        self.fn = fn
        self.options = CPU_COMPILER_OPTIONS if options is None else options
        self.options_disabled = False
        self._jitted = {}

    def _get(self, top_level: bool = True, args=()):
        # compiler options are only allowed on a top-level jit (not inside jit/vmap/grad traces)
        options = self.options(*args) if callable(self.options) else self.options
        use = top_level and not self.options_disabled and jax.default_backend() == "cpu" and bool(options)
        key = (jax.default_backend(), tuple(sorted(options.items())) if use else None)
        if key not in self._jitted:
            opts = dict(options) if use else None

            def call(dynamic, static):
                treedef, static_leaves = static
                leaves = [s if d is None else d for d, s in zip(dynamic, static_leaves)]
                return self.fn(*jax.tree_util.tree_unflatten(treedef, leaves))

            self._jitted[key] = jax.jit(call, static_argnums=(1,), compiler_options=opts)
        return self._jitted[key]

    @staticmethod
    def _top_level() -> bool:
        try:
            module, name = TRACE_STATE_CLEAN
            return bool(getattr(importlib.import_module(module), name)())
        except Exception:  # a private API: without it, never pass options
            return False

    @staticmethod
    def _split(args):
        leaves, treedef = jax.tree_util.tree_flatten(args)
        arr = [eqx.is_array(x) for x in leaves]
        dynamic = [x if a else None for x, a in zip(leaves, arr)]
        static_leaves = tuple(None if a else x for x, a in zip(leaves, arr))
        return dynamic, (treedef, static_leaves)

    @staticmethod
    def _rejects_options(exc: Exception) -> bool:
        msg = str(exc)
        return "compiler_options" in msg or "compile option" in msg

    def _run(self, method: str, args):
        dynamic, static = self._split(args)
        top = self._top_level()
        fn = self._get(top, args)
        try:
            return getattr(fn, method)(dynamic, static) if method else fn(dynamic, static)
        except Exception as exc:
            if not (top and not self.options_disabled and self._rejects_options(exc)):
                raise
            self.options_disabled = True
            fn = self._get(False, args)
            return getattr(fn, method)(dynamic, static) if method else fn(dynamic, static)

    def __call__(self, *args):
        return self._run("", args)

    def lower(self, *args):
        return self._run("lower", args)


CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
# the private JAX function telling whether no trace is active (jit/vmap/grad): (module, name)
TRACE_STATE_CLEAN = ("jax._src.core", "trace_state_clean")

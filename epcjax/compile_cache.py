"""JAX's persistent compilation cache as the package sets it: on by default, in one folder.

Why on by default: tracing and compiling the first derivative of an M0 solve takes seconds to tens
of seconds, and every new process would pay it again; with the cache a second process with the
same programs loads the executables instead (docs/performance.md "Compile time").

``import epcjax`` calls ``configure_compile_cache(at_import=True)`` before it runs any JAX
operation; the command line calls it again with its ``--no-compile-cache`` flag; Dask sweep
workers call `enable_compile_cache` with the client's folder. Nothing here imports the rest of
the package.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

# Cache every executable, however short its compile: JAX's default (1 s) would leave out the many
# smaller programs a run compiles (the initial-value and output evaluations, the interpolations),
# and a second process would still compile those.
CACHE_MIN_COMPILE_TIME_S = 0.0
OFF_VALUES = ("0", "false", "no", "off")


def enable_compile_cache(path) -> bool:
    """Point JAX's persistent compilation cache of this process at the folder ``path`` (created if
    missing): every executable that took >= `CACHE_MIN_COMPILE_TIME_S` to compile is stored there,
    and a process that finds one loads it instead of compiling. Returns False (and changes
    nothing) where the folder cannot be created.

    JAX binds the cache to the folder of its first compilation with a cache; switching to another
    folder later starts the cache afresh on it. The one place the package sets these options
    (`configure_compile_cache` at import and on the command line, sweep workers)."""
    path = str(Path(path).expanduser().absolute())
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    previous = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_TIME_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    if previous and previous != path:
        from jax.experimental.compilation_cache import compilation_cache

        compilation_cache.reset_cache()
    return True


def compile_cache_dir() -> Path:
    """Where the package's cache lives: ``$EPCJAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/epcjax/jax``,
    else ``~/.cache/epcjax/jax``."""
    if os.environ.get("EPCJAX_CACHE_DIR"):
        return Path(os.environ["EPCJAX_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "epcjax" / "jax"


def compile_cache_enabled(flag_off: bool = False) -> bool:
    """False where ``flag_off`` (the command line's ``--no-compile-cache``) or
    ``$EPCJAX_COMPILE_CACHE`` is 0/false/no/off."""
    return not flag_off and os.environ.get("EPCJAX_COMPILE_CACHE", "1").strip().lower() not in OFF_VALUES


def configure_compile_cache(flag_off: bool = False, *, at_import: bool = False) -> Path | str | None:
    """Turn JAX's persistent compilation cache on in `compile_cache_dir` (returns the folder) or,
    where `compile_cache_enabled` says no, off (returns None).

    ``at_import`` (what ``import epcjax`` runs): a cache folder that the user already gave JAX
    (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is kept as it is, and the opt-out leaves
    JAX's settings untouched. JAX has one cache per process: it serves every jitted function of
    the process, the user's too. A folder that cannot be created leaves the cache off."""
    if at_import and jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    path = compile_cache_dir()
    if compile_cache_enabled(flag_off) and enable_compile_cache(path):
        return path
    if not at_import:
        jax.config.update("jax_compilation_cache_dir", None)
    return None

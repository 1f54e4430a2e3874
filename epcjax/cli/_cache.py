"""JAX's persistent compilation cache for the command line.

Compiling the solvers is most of the wall time of a first ``epcjax simulate``; with the cache on,
the XLA executables are stored on disk and a later process with the same programs loads them
instead of compiling. The cache is on by default in ``$EPCJAX_CACHE_DIR`` if set, otherwise
``$XDG_CACHE_HOME/epcjax/jax`` or ``~/.cache/epcjax/jax``; ``--no-compile-cache`` or
``EPCJAX_COMPILE_CACHE=0`` turn it off.

JAX reads the cache settings when it compiles its first program with a cache folder set, so
`configure` must run before the command compiles anything; it applies to the whole process.
"""

from __future__ import annotations

import os
from pathlib import Path

OFF_VALUES = ("0", "false", "no", "off")

# Cache every executable that took at least this long to compile. JAX's default (1 s) would leave
# out the many smaller programs a run compiles (the initial-value and output evaluations, the
# interpolations); below ~0.1 s loading the entry costs about as much as compiling it.
MIN_COMPILE_TIME_S = 0.1


def cache_dir() -> Path:
    """Where the cache lives: ``$EPCJAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/epcjax/jax``, else ``~/.cache/epcjax/jax``."""
    if os.environ.get("EPCJAX_CACHE_DIR"):
        return Path(os.environ["EPCJAX_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "epcjax" / "jax"


def enabled(flag_off: bool = False) -> bool:
    """False where ``--no-compile-cache`` was given or ``EPCJAX_COMPILE_CACHE`` is 0/false/no/off."""
    return not flag_off and os.environ.get("EPCJAX_COMPILE_CACHE", "1").strip().lower() not in OFF_VALUES


def configure(flag_off: bool = False) -> Path | None:
    """Turn the persistent compilation cache on (returns its folder) or off (returns None).

    Sets ``jax_compilation_cache_dir``, ``jax_persistent_cache_min_compile_time_secs`` and
    ``jax_persistent_cache_min_entry_size_bytes`` (-1: no size limit). Off sets the folder to
    None. A folder that cannot be created leaves the cache off (the command still runs).
    """
    import jax

    if not enabled(flag_off):
        jax.config.update("jax_compilation_cache_dir", None)
        return None
    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        jax.config.update("jax_compilation_cache_dir", None)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path

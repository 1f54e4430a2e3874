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
    """Turn the persistent compilation cache on in `cache_dir` (returns the folder;
    `epcjax.solvers.enable_compile_cache` sets JAX's options) or off (returns None: the folder
    option set to None). A folder that cannot be created leaves the cache off (the command still
    runs).
    """
    import jax

    from ..solvers import enable_compile_cache

    path = cache_dir()
    if enabled(flag_off) and enable_compile_cache(path):
        return path
    jax.config.update("jax_compilation_cache_dir", None)
    return None

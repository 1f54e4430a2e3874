"""JAX's persistent compilation cache for the command line.

Compiling the solvers is most of the wall time of a first ``epcjax simulate``; with the cache on,
the XLA executables are stored on disk and a later process with the same programs loads them
instead of compiling. ``import epcjax`` turns it on (`epcjax.compile_cache`) in
``$EPCJAX_CACHE_DIR`` if set, otherwise ``$XDG_CACHE_HOME/epcjax/jax`` or ``~/.cache/epcjax/jax``;
a command applies ``--no-compile-cache`` and ``EPCJAX_COMPILE_CACHE=0`` (off) before it compiles
anything, for the whole process.
"""

from __future__ import annotations

from ..compile_cache import compile_cache_dir as cache_dir  # noqa: F401  (epcjax.cli.compile_cache_dir)
from ..compile_cache import compile_cache_enabled as enabled  # noqa: F401
from ..compile_cache import configure_compile_cache as configure  # noqa: F401

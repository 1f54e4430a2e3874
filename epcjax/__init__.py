"""epcjax: a differentiable simulator of electro-pneumatic clutch actuators, in JAX.

Importing epcjax enables float64 in JAX (``jax_enable_x64``) once, for the whole process: the
plant's states span 1e-7 m valve strokes to 1e6 Pa pressures, and the implicit solvers fail in
float32 at the working tolerances. Set it before creating any JAX array you pass to epcjax.

Importing epcjax also turns JAX's persistent compilation cache on, in ``$EPCJAX_CACHE_DIR`` or
``~/.cache/epcjax/jax`` (``$XDG_CACHE_HOME`` honoured), unless JAX already has a cache folder: a
second process with the same programs loads its executables instead of compiling them. It serves
every jit of the process (JAX has one cache). Opt out with ``EPCJAX_COMPILE_CACHE=0`` in the
environment before the import (`epcjax.compile_cache`).

Importing epcjax also registers the Gymnasium ids ``epcjax/ClutchM{0,1,2}-v0`` (string entry
points into `envs`; nothing heavy is imported).

Physics from K. Szimandl (2015), PhD thesis, BME; equations restated in MODEL.md.
"""

import jax

jax.config.update("jax_enable_x64", True)

from .compile_cache import configure_compile_cache as _configure_compile_cache  # noqa: E402

_configure_compile_cache(at_import=True)  # before the first JAX operation of the package

from . import characteristic, inputs, params, scenarios, switches  # noqa: E402
from .characteristic import CubicFl2, PchipTable  # noqa: E402
from .inputs import DutySchedule, IdealValveFlow, MassFlowSchedule, MaxMassFlow  # noqa: E402
from .models import M0, M1, M2, make_model  # noqa: E402
from .params import Params, default_params  # noqa: E402
from .scenarios import get_scenario  # noqa: E402
from .smoothing import DEFAULT, HARD, Smoothing  # noqa: E402
from .solvers import RESULTS, ROS34PW2, Rodas4, Rodas5P, SolveError, SolverConfig, Trajectory, simulate, solve  # noqa: E402
from . import gym_registration as _gym_registration  # noqa: E402

_gym_registration.register()  # gymnasium.make("epcjax/ClutchM2-v0") works after `import epcjax`

__version__ = "0.1.0"

__all__ = [
    "M0", "M1", "M2", "make_model", "Params", "default_params", "Smoothing", "DEFAULT", "HARD",
    "DutySchedule", "MassFlowSchedule", "IdealValveFlow", "MaxMassFlow", "PchipTable", "CubicFl2",
    "SolverConfig", "SolveError", "Trajectory", "solve", "simulate", "get_scenario",
    "Rodas5P", "Rodas4", "ROS34PW2", "RESULTS",
    "characteristic", "inputs", "params", "scenarios", "switches",
]  # fmt: skip

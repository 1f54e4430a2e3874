"""Analysis on top of the solver: sensitivity functions S(t) and gradients, vectorised sweeps,
M2's stability, parameter identification, and the model-deviation indices (3.3).

Each is a module of its own (``from epcjax.analysis import sensitivity as sens``).
"""

from . import deviation as deviation
from . import identify as identify
from . import sensitivity as sensitivity
from . import stability as stability
from . import sweep as sweep

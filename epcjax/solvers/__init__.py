"""The solver layer: configuration, the Rosenbrock family, the fused fast loop, the hybrid
(event) solve of hard-mode M0, the waveform-relaxation scheme for PWM intervals, trajectories.

Nothing here names a particular plant: what a solver needs to know of a model (its Jacobian
sparsity, whether fixed steps are safe, its state scale) the model declares itself.
"""

from ._config import ADJOINTS as ADJOINTS
from ._config import EXPLICIT as EXPLICIT
from ._config import IMPLICIT as IMPLICIT
from ._config import ROOT_FINDERS as ROOT_FINDERS
from ._config import ROSENBROCK as ROSENBROCK
from ._config import SOLVERS as SOLVERS
from ._config import SolverConfig as SolverConfig
from ._config import as_solver as as_solver
from ._config import solver_name as solver_name
from ._controller import QuantisedPIDController as QuantisedPIDController
from ._controller import StepControl as StepControl
from ._fixed import interval_config as interval_config
from ._fixed import rk4_interval as rk4_interval
from ._hybrid import solve_hybrid as solve_hybrid
from ._integrate import solve_jit as solve_jit
from ._integrate import solve_options as solve_options
from ._jit import CPU_COMPILER_OPTIONS as CPU_COMPILER_OPTIONS
from ._jit import FilterJit as FilterJit
from ._results import RESULTS as RESULTS
from ._results import from_code as result_from_code
from ._rosenbrock import AbstractRosenbrock as AbstractRosenbrock
from ._rosenbrock import ROS34PW2 as ROS34PW2
from ._rosenbrock import Rodas4 as Rodas4
from ._rosenbrock import Rodas5P as Rodas5P
from ._rosenbrock import RosenbrockInterpolation as RosenbrockInterpolation
from ._rosenbrock import Tableau as Tableau
from ._solve import evaluate_outputs as evaluate_outputs
from ._solve import output_grid as output_grid
from ._solve import simulate as simulate
from ._solve import solve as solve
from ._trajectory import SolveError as SolveError
from ._trajectory import Trajectory as Trajectory
from ._trajectory import result_message as result_message
from ._waveform import check_queue as check_queue
from ._waveform import split_interval as split_interval

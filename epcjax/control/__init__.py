"""Chapter 5 of the thesis in the loop: position controllers, mass-flow control, observer, the
test sequences and indices of Section 5.6, and Table 5.1 (docs/control.md).

* `loop` - the sampled-data closed loop (`ClosedLoop`, `step`, `run`, `simulate`, `run_batch`)
* `lq` - LQ servo (5.1)-(5.6); `hinf` - H-inf with exact linearisation (5.7)-(5.8);
  `smc` - sliding mode (5.16)-(5.19); `observer` - high-gain observer (5.23)-(5.29)
* `massflow` - static and dynamic mass-flow decomposition (Section 5.4), valve characteristics
* `sequences`, `indices` - Section 5.6; `benchmark` - Table 5.1; `tuning` - the grid searches
"""

from .base import X100, X_STAR, Command, Estimate, Measurement, RefSample
from .loop import (
    ClosedLoop,
    DirectMassFlow,
    LoopResult,
    LoopState,
    Metered,
    TrueState,
    ValveCommand,
    batch_simulate,
    control,
    init_state,
    plant_step,
    rest_state,
    run,
    run_batch,
    simulate,
    step,
)
from .benchmark import make_loop, smc_baseline
from .lq import LQServo
from .observer import HighGainObserver
from .sequences import Reference, engagement_test, get_test, step_test
from .smc import SlidingMode

__all__ = [
    "X100", "X_STAR", "Command", "Estimate", "Measurement", "RefSample", "ClosedLoop", "DirectMassFlow",
    "LoopResult", "LoopState", "Metered", "TrueState", "ValveCommand", "batch_simulate", "control", "init_state",
    "make_loop", "smc_baseline",
    "plant_step", "rest_state", "run", "run_batch", "simulate", "step", "LQServo", "HighGainObserver",
    "Reference", "engagement_test", "get_test", "step_test", "SlidingMode",
]  # fmt: skip

"""Shared, session-scoped fixtures of the control tests: compiled loops are built once.

The M2 loop fixture (`smc_step_m2`) is the one closed loop the tests simulate; the M0 check
of the dynamic decomposition compiles one vmapped M0 solve. Short horizons throughout.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import epcjax  # noqa: F401  (float64)

warnings.filterwarnings("ignore", category=FutureWarning)


@pytest.fixture(scope="session")
def m2():
    return epcjax.make_model("m2")


@pytest.fixture(scope="session")
def short_step():
    """A 0 -> 6 mm step at 0.05 s, 0.5 s long (100 intervals: one chunk of the quick CLI run;
    a Reference of the tests' shape: same compile)."""
    from epcjax.control.sequences import N_SEGMENTS, Reference

    t = [0.0, 0.05] + [1.0 + i for i in range(N_SEGMENTS - 2)]
    x = [0.0, 6e-3] + [6e-3] * (N_SEGMENTS - 2)
    return Reference(np.asarray(t), np.asarray(x), np.zeros(N_SEGMENTS), horizon=0.5)


@pytest.fixture(scope="session")
def smc_params():
    from epcjax.control.smc import SMC_DEFAULT

    return dict(SMC_DEFAULT)


@pytest.fixture(scope="session")
def smc_step_m2(m2, short_step, smc_params):
    """Simplified (w_eq = 0) and full (w_eq = 1) SMC on M2 for the short step: one vmapped batch,
    one compile."""
    import jax.numpy as jnp

    from epcjax.control.loop import ClosedLoop, DirectMassFlow, batch_simulate
    from epcjax.control.smc import SlidingMode

    p = smc_params
    th = jnp.array([[p["lam"], p["k"], p["phi"], w] for w in (0.0, 1.0)])

    def make(t):
        ctrl = SlidingMode(lam=t[0], k=t[1], phi=t[2], w_eq=t[3])
        return ClosedLoop(plant=m2, controller=ctrl, allocator=DirectMassFlow(), n_sub=5)  # as benchmark.make_loop

    simple, full = batch_simulate(make, th, short_step, progress=False, max_chunk=100)
    return {"simple": simple, "full": full}

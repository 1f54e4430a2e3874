"""Shared fixtures: models and solved scenario trajectories, compiled once per session."""

from __future__ import annotations

import functools
import os

# The CLI's persistent compilation cache stays off in the tests (in-process `epcjax.cli.main`
# calls would otherwise switch it on for the rest of the session); tests/cli checks it.
os.environ.setdefault("EPCJAX_COMPILE_CACHE", "0")

import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

import epcjax  # noqa: E402

# JAX dispatches eagerly op by op in property tests: no per-example deadline (the machines are shared).
settings.register_profile("epcjax", deadline=None, max_examples=60)
settings.load_profile("epcjax")

# One output-grid length for every scenario run in the tests, so that each model compiles once.
N_SAVE = 2801


def pytest_xdist_make_scheduler(config, log):
    """pytest-xdist's ``--dist loadfile`` (one file per worker at a time), with tests/analysis as
    one unit: its background jobs (tests/analysis/conftest.py) then start in one worker only."""
    from xdist.scheduler import LoadFileScheduling

    class Scheduling(LoadFileScheduling):
        def _split_scope(self, nodeid):  # private API of pytest-xdist (capped < 4 in pyproject.toml)
            scope = super()._split_scope(nodeid)
            return "tests/analysis" if scope.startswith("tests/analysis/") else scope

    return Scheduling(config, log)


@pytest.fixture(scope="session")
def hand_reference():
    """A 12-segment `Reference` by hand: hold at 5 mm (0-1 s); jump down to 2 mm (1-2 s); a ramp
    on without a jump, -1 mm/s (2-3 s); jump up to 8 mm (3-3.5 s); a hold entered without a jump
    (3.5-4 s); a ramp up without a jump, 2 mm/s (4-5 s); then padding segments from 6 s on."""
    import numpy as np

    from epcjax.control.sequences import N_SEGMENTS, Reference

    t, x, s = [0.0, 1.0, 2.0, 3.0, 3.5, 4.0], [5e-3, 2e-3, 2e-3, 8e-3, 8e-3, 8e-3], [0.0, 0.0, -1e-3, 0.0, 0.0, 2e-3]
    pad = N_SEGMENTS - len(t)
    return Reference(np.asarray(t + [6.0 + i for i in range(pad)]), np.asarray(x + [1e-2] * pad),
                     np.asarray(s + [0.0] * pad), horizon=5.0)  # fmt: skip


@pytest.fixture(scope="session")
def models():
    return {
        "m0": epcjax.make_model("m0"),
        "m0_hard": epcjax.make_model("m0", smoothing="hard"),
        "m1": epcjax.make_model("m1"),
        "m1_hard": epcjax.make_model("m1", smoothing="hard"),
        "m2": epcjax.make_model("m2"),
    }


@pytest.fixture(scope="session")
def run(models):
    """``run(model_key, scenario)`` -> Trajectory (cached for the session)."""

    @functools.cache
    def _run(key: str, scenario: str):
        return epcjax.simulate(models[key], scenario, n_save=N_SAVE)

    return _run


@pytest.fixture(scope="session")
def outputs(models, run):
    """``outputs(model_key, scenario)`` -> dict of algebraic outputs along the trajectory."""
    from epcjax.scenarios import get_scenario
    from epcjax.solvers import evaluate_outputs

    @functools.cache
    def _outputs(key: str, scenario: str):
        model = models[key]
        setup = get_scenario(scenario).setup(model.name)
        return evaluate_outputs(model, setup.inputs, run(key, scenario))

    return _outputs

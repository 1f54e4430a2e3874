"""Session-scoped envs of the env tests: each (core, batched) compiles once per session.

Short episodes throughout; the single envs of `check_env` are reused by the reward, seeding
and robustness tests (new `EnvParams` leaves do not recompile)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import envs  # noqa: F401  (registers the ids)
import epcjax  # noqa: F401  (float64)

warnings.filterwarnings("ignore", category=FutureWarning)


@pytest.fixture(scope="session")
def m2_env():
    import gymnasium

    return gymnasium.make("epcjax/ClutchM2-v0", render_mode="rgb_array", episode_steps=40).unwrapped


@pytest.fixture(scope="session")
def m1_env():
    import gymnasium

    return gymnasium.make("epcjax/ClutchM1-v0", episode_steps=40).unwrapped


@pytest.fixture(scope="session")
def short_ref():
    """A reference of the tests' shape: rest at 5 mm, a jump at 10 ms to ``level`` [m]."""
    from epcjax.control.sequences import N_SEGMENTS, Reference

    def make(level: float, horizon: float = 0.2):
        t = [0.0, 0.01] + [horizon + 1.0 + i for i in range(N_SEGMENTS - 2)]
        x = [5e-3, level] + [level] * (N_SEGMENTS - 2)
        return Reference(np.asarray(t), np.asarray(x), np.zeros(N_SEGMENTS), horizon=horizon)

    return make

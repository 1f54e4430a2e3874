"""The plant-agnostic per-interval presets of `epcjax.solvers._fixed` the env uses."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import epcjax  # noqa: F401  (float64)
from envs.params import fast_config
from epcjax.solvers import SolverConfig
from epcjax.solvers._fixed import interval_config, rk4_interval


class Decay(eqx.Module):
    """y' = -lambda y + u: any object with ``vector_field`` is a model to `rk4_interval`."""

    lam: float = 300.0

    def vector_field(self, t, y, u):
        return -self.lam * y + u


def test_rk4_interval_has_fourth_order_error_and_holds_the_input():
    y0, T = jnp.array([1.0, 2.0]), 5e-3
    exact = np.exp(-300.0 * T) * np.asarray(y0)
    errs = []
    for n in (5, 10):
        y1, code, steps, ys = rk4_interval(Decay(), lambda t, y, m: 0.0, y0, 0.0, T, n)
        errs.append(np.max(np.abs(np.asarray(y1) - exact)))
        assert int(code) == 0 and int(steps) == n and ys.shape == (n, 2)
        np.testing.assert_array_equal(ys[-1], y1)
    assert errs[0] < 1e-4 and 12 < errs[0] / errs[1] < 20  # ~2^4 per halving of h
    # a held input u: the steady state u / lambda is a fixed point of the scheme
    y1, *_ = rk4_interval(Decay(), lambda t, y, m: 3.0, jnp.array([0.01]), 0.0, T, 5, save=False)
    np.testing.assert_allclose(y1, [0.01], rtol=1e-12)


def test_interval_config_and_the_env_presets():
    def config(solver, tol, dt0, max_steps):
        return SolverConfig(solver=solver, rtol=tol, atol=tol, dt0=dt0, max_steps=max_steps)

    assert eqx.tree_equal(interval_config(stiff=True, tol=1e-4), config("rodas5p", 1e-4, 1e-6, 16384))
    assert eqx.tree_equal(interval_config(stiff=False, tol=1e-8), config("tsit5", 1e-8, 1e-4, 4096))
    assert eqx.tree_equal(fast_config("m0"), config("rodas5p", 1e-4, 1e-6, 16384))
    assert eqx.tree_equal(fast_config("m1"), config("rodas5p", 1e-6, 1e-6, 16384))
    assert eqx.tree_equal(fast_config("m2"), config("tsit5", 1e-8, 1e-4, 4096))

"""The M2 env's default fixed-step RK4 against the adaptive Tsit5 (rtol 1e-8) it replaced."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from envs.jit import jit
from envs.core import ClutchCore, make_core


def test_integrator_defaults_and_validation():
    assert make_core("epcjax/ClutchM2-v0").integrator_kind == "rk4"
    assert ClutchCore(model="m1").integrator_kind == "adaptive"
    assert ClutchCore(model="m0").integrator_kind == "split"
    assert ClutchCore(model="m0", integrator="adaptive").integrator_kind == "adaptive"
    assert make_core("m2", integrator="adaptive").integrator_kind == "adaptive"
    with pytest.raises(ValueError, match="multiple of n_sub"):
        make_core("m2", n_sub=3)
    with pytest.raises(ValueError, match="non-stiff M2 only"):
        ClutchCore(model="m1", integrator="rk4")
    with pytest.raises(ValueError, match="for M0 only"):
        ClutchCore(model="m1", integrator="split")
    with pytest.raises(ValueError, match="'auto', 'adaptive', 'rk4' or 'split'"):
        ClutchCore(model="m0", integrator="euler")


def test_rk4_matches_the_adaptive_solve_on_random_actions():
    """Same resets, same random actions (sigma in [-1, 1], 4 envs x 60 intervals), fine
    samples on the 1 ms grid (n_sub = 5): stroke within 1 um, pressure within 20 Pa, rewards
    within 1e-4 (measured: 7e-8 m, 0.9 Pa, 1.3e-5 on 64 x 300; docs/rl.md)."""
    out = {}
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    acts = jax.random.uniform(jax.random.PRNGKey(4), (60, 4, 1), minval=-1.0, maxval=1.0)
    for integ in ("rk4", "adaptive"):
        core = make_core("m2", integrator=integ, n_sub=5)
        params = core.default_params()

        def roll(keys, acts, core=core, params=params):
            _, st = jax.vmap(core.reset, in_axes=(0, None))(keys, params)

            def body(st, a):
                _, st2, r, _, _, info = jax.vmap(core.transition, in_axes=(0, 0, 0, None))(keys, st, a, params)
                return st2, (info["x_fine"], info["p_ch"], r, info["failure"])

            return jax.lax.scan(body, st, acts)[1]

        # compiled with XLA's backend optimisation off: this short run is mostly compilation
        out[integ] = [np.asarray(o) for o in jit(roll, fast_compile=True)(keys, acts)]
    (xa, pa, ra, fa), (xb, pb, rb, fb) = out["rk4"], out["adaptive"]
    assert not fa.any() and not fb.any()
    assert np.ptp(xb) > 1e-3  # the random actions move the piston
    assert np.max(np.abs(xa - xb)) < 1e-6
    assert np.max(np.abs(pa - pb)) < 20.0
    assert np.max(np.abs(ra - rb)) < 1e-4

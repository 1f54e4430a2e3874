"""`envs.jit.jit(..., fast_compile=True)` compiles the same results as the default options."""

from __future__ import annotations

import jax
import numpy as np
from epcjax.solvers import CPU_COMPILER_OPTIONS

from envs.core import make_core
from envs.jit import FAST_COMPILE_OPTIONS


def test_fast_compile_rollout_equals_the_default_compile():
    """Nine M1 transitions of two vmapped envs in a `lax.scan` (the shape of a PPO collection),
    compiled with the fast-compile options and with the defaults: the same truncations and no
    solver failure, rewards equal to round-off. Can fail: with XLA's backend optimisation at
    level 0 (the former fast-compile setting) both lanes report a solver failure at their 7th
    transition that no other level reports."""
    core = make_core("m1")
    params = core.default_params(max_steps=300)
    n = 2

    def roll(keys):
        _, state = jax.vmap(core.reset, in_axes=(0, None))(keys, params)

        def body(st, k):
            a = jax.random.uniform(k, (n, 4))
            _, st, r, _, tr, info = jax.vmap(core.transition, in_axes=(0, 0, 0, None))(jax.random.split(k, n), st, a,
                                                                                      params)  # fmt: skip
            return st, (r, tr, info["failure"])

        return jax.lax.scan(body, state, jax.random.split(jax.random.PRNGKey(1), 9))[1]

    keys = jax.random.split(jax.random.PRNGKey(0), n)
    out = {name: jax.jit(roll, compiler_options=CPU_COMPILER_OPTIONS | opts)(keys)
           for name, opts in (("default", {}), ("fast", FAST_COMPILE_OPTIONS))}  # fmt: skip
    (r0, tr0, f0), (r1, tr1, f1) = (tuple(np.asarray(a) for a in out[k]) for k in ("default", "fast"))
    assert not f0.any() and not tr0.any()
    assert not f1.any() and not tr1.any()
    np.testing.assert_allclose(r1, r0, rtol=1e-9, atol=1e-12)

"""The SMC baseline driving the M2 env reproduces the controller issue's closed loop
(`epcjax.control.loop.simulate` of `make_loop("SMC")`) on the same reference."""

from __future__ import annotations

import jax
import numpy as np

from training.baselines import smc_policy


def test_smc_in_the_env_reproduces_the_closed_loop(m2_env, short_ref):
    from epcjax.control.benchmark import make_loop
    from epcjax.control.loop import simulate

    env = m2_env
    ref = short_ref(8e-3, horizon=0.1)  # a 3 mm step up at 10 ms
    p0 = env.params
    env.params = p0.replace(ref_mode="custom", custom_ref=ref, max_steps=20)
    try:
        smc = smc_policy(env.core, env.params, name="SMC")
        pol = jax.jit(lambda st: smc(None, None, st))
        env.reset(seed=0)
        x_env, trunc = [], False
        for _ in range(20):
            a = np.asarray(pol(env.state), np.float32)
            _, r, te, trunc, info = env.step(a)
            x_env.append(info["x_pst"])
        assert trunc and not info["failure"]
    finally:
        env.params = p0
    res = simulate(make_loop("SMC"), ref, t1=0.1, progress=False)
    t, x = res.columns["t"], res.columns["x_pst"]
    t_env = 5e-3 * np.arange(1, 21)
    x_loop = np.interp(t_env[:-1], t, x)  # the loop saves t_k .. t_k + 4 ms; its last point is t = 99 ms
    np.testing.assert_allclose(np.asarray(x_env)[:-1], x_loop, atol=2e-7)  # m; the step moves 3 mm
    assert np.ptp(x_env) > 2e-3

"""The low-passed tracking error in the observation (`ClutchCore.error_lowpass`)."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from envs.gym_env import build
from envs.params import TS

TAU = 0.05  # s: ten intervals, so that the filter moves visibly within a short episode


def _ramp():
    """5 mm at rest, then a ramp to 25 mm over 0.15 s: the reference moves every interval, so a
    filter that read it at another instant than the measurement shows."""
    from epcjax.control.sequences import N_SEGMENTS, Reference

    t = [0.0, 0.02, 0.17] + [1.0 + i for i in range(N_SEGMENTS - 3)]
    x = [5e-3, 5e-3] + [25e-3] * (N_SEGMENTS - 2)
    slope = [0.0, 20e-3 / 0.15] + [0.0] * (N_SEGMENTS - 2)
    return Reference(np.asarray(t), np.asarray(x), np.asarray(slope), horizon=0.2)


@pytest.fixture(scope="module")
def m2_lowpass():
    # sensor noise (Table 2.7: x +-0.8 mm) makes the first measured error, where the filter starts, nonzero
    core, params = build("m2", error_lowpass=TAU, reference=_ramp(), episode_steps=40, noise=1.0)
    return core, params


def test_entry_is_named_and_counted(m2_lowpass):
    core, _ = m2_lowpass
    plain, _ = build("m2", episode_steps=40)
    assert core.obs_dim == plain.obs_dim + 1
    assert core.obs_names() == plain.obs_names() + ("error_lowpass",)


def test_filter_is_the_exact_first_order_lowpass_of_the_observed_error(m2_lowpass):
    """Against a numpy recursion on the observation's own ``error`` entry: e_lp_0 = e_0 and
    e_lp_{k+1} = a e_lp_k + (1 - a) e_{k+1} with a = exp(-Ts/tau) (a first-order lag of a held
    input, discretised exactly)."""
    core, params = m2_lowpass
    names = core.obs_names()
    ie, il = names.index("error"), names.index("error_lowpass")
    obs, state = core.reset(jax.random.PRNGKey(3), params)
    step = jax.jit(core.transition)
    rng = np.random.default_rng(0)
    errors, lowpass, refs = [float(obs[ie])], [float(obs[il])], []
    for k in range(30):
        obs, state, _, _, _, info = step(jax.random.PRNGKey(100 + k), state, rng.uniform(-1, 1, size=1), params)
        errors.append(float(obs[ie]))
        lowpass.append(float(obs[il]))
        refs.append(float(info["x_ref"]))
    assert np.ptp(np.diff(refs[3:30])) < 1e-9 < np.min(np.diff(refs[3:30]))  # a ramp over these steps
    a = math.exp(-TS / TAU)
    expect = [errors[0]]
    for e in errors[1:]:
        expect.append(a * expect[-1] + (1 - a) * e)
    assert abs(errors[0]) > 1e-3  # the first measurement is off the reference: the filter's start shows
    assert np.ptp(errors) > 0.05  # the error moves, so a wrong gain or lag shows
    np.testing.assert_allclose(lowpass, expect, atol=2e-6)  # float32 observations


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "0.1", True])
def test_bad_time_constant_is_refused_with_its_value(bad):
    with pytest.raises(ValueError, match=r"error_lowpass must be a time constant in \[0, inf\) s.*" + repr(bad)):
        build("m2", error_lowpass=bad)

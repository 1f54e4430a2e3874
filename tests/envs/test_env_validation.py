"""`EnvParams.validate`: out-of-range concrete fields raise a ValueError naming the field (no
solves, no compiles); traced fields are passed through, so jit/vmap over params still work."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epcjax  # noqa: F401  (float64)
from envs.core import ClutchCore, EnvParams
from epcjax.params import default_params

NAN = float("nan")


@pytest.fixture(scope="module")
def params():
    return EnvParams(plant=default_params("m2"))


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(x0_jitter=NAN), r"x0_jitter must be finite and >= 0 m, got nan"),
        (dict(x0_jitter=float("inf")), r"x0_jitter must be finite and >= 0"),
        (dict(x0_jitter=-1e-3), r"x0_jitter must be finite and >= 0"),
        (dict(length_jitter=-1), r"length_jitter must be an integer >= 0, got -1"),
        (dict(rel_box=((1.2, 0.8), (0.9, 1.1), (0.7, 1.3))), r"rel_box rows \[lo, hi\] must be finite with 0 < lo"),
        (dict(rel_box=((0.0, 1.2), (0.9, 1.1), (0.7, 1.3))), r"0 < lo <= hi"),
        (dict(rel_box=((-0.5, 1.2), (0.9, 1.1), (0.7, 1.3))), r"0 < lo <= hi"),
        (dict(rel_box=((0.8, NAN), (0.9, 1.1), (0.7, 1.3))), r"0 < lo <= hi"),
        (dict(rel_box=((0.8, 1.2), (0.9, 1.1))), r"rel_box must have shape \(3, 2\)"),
        (dict(w_air=NAN), r"w_air must be finite and >= 0"),
        (dict(w_over=-5.0), r"w_over must be finite and >= 0, got -5.0"),
        (dict(randomize=1.5), r"randomize must lie in \[0, 1\]"),
        (dict(max_steps=0), r"max_steps must be >= 1"),
    ],
)
def test_env_params_reject_bad_fields(params, kw, match):
    with pytest.raises(ValueError, match=match):
        params.replace(**kw)
    with pytest.raises(ValueError, match=match):  # the constructor checks the same
        EnvParams(plant=params.plant, **kw)


def test_env_params_accept_edge_values(params):
    p = params.replace(x0_jitter=0.0, length_jitter=0, rel_box=((1.0, 1.0), (0.9, 1.1), (0.5, 2.0)))
    assert p.validate() is p


def test_validate_skips_traced_fields(params):
    """Inside jit the leaves are tracers: replace/validate must neither raise nor return None."""

    @jax.jit
    def f(xj, box):
        p = params.replace(x0_jitter=xj, rel_box=box)
        assert p is not None
        return p.x0_jitter + jnp.sum(p.rel_box)

    assert float(f(1e-3, jnp.asarray(params.rel_box))) == pytest.approx(1e-3 + float(np.sum(params.rel_box)))


def test_the_env_builder_rejects_bad_jitters():
    from envs.gym_env import build

    with pytest.raises(ValueError, match="x0_jitter must be finite"):
        build("m2", x0_jitter=NAN)
    with pytest.raises(ValueError, match="length_jitter must be an integer >= 0"):
        build("m2", length_jitter=-5)
    assert isinstance(build("m2", length_jitter=3)[0], ClutchCore)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(model="m0", queue=0), r"queue must be None or a number of lanes per env > 0, got 0"),
        (dict(model="m0", queue=True), r"queue must be None or a number of lanes per env > 0, got True"),
        (dict(model="m0", queue=NAN), r"queue must be None or a number of lanes per env > 0, got nan"),
        (dict(model="m1", queue=1.0), r"queue is for the split integrator \(M0\), not 'adaptive' \(M1\)"),
        (dict(model="m0", integrator="adaptive", queue=1.0), r"queue is for the split integrator"),
    ],
)
def test_a_queue_needs_the_split_integrator_and_a_positive_lane_count(kw, match):
    with pytest.raises(ValueError, match=match):
        ClutchCore(**kw)


def test_the_vector_env_queues_the_split_scheme_and_nothing_else():
    """`ClutchVectorEnv` (what make_vec returns) sets the split scheme's work queues on M0 (no
    Gymnasium env is differentiated), leaves them off elsewhere and takes an explicit None."""
    from envs.vector import QUEUE, ClutchVectorEnv

    assert ClutchVectorEnv(num_envs=2, model="m0").core.queue == QUEUE == 1.0
    assert ClutchVectorEnv(num_envs=2, model="m0", queue=None).core.queue is None
    assert ClutchVectorEnv(num_envs=2, model="m0", integrator="adaptive").core.queue is None
    assert ClutchVectorEnv(num_envs=2, model="m1").core.queue is None
    assert ClutchCore(model="m0").queue is None  # the core alone (what BPTT differentiates): off

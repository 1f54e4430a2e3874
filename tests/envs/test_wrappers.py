"""The composable pieces of the env: sensors (noise as a wrapper), plant samplers (domain
randomisation as a wrapper), their use in `ClutchCore`, and the base's same-step auto-reset."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import epcjax  # noqa: F401  (float64)
from envs.base import Environment
from envs.core import ClutchCore
from envs.observations import NOISE_AMPLITUDE, IdealSensor, UniformNoise
from envs.randomisation import DomainRandomisation, NominalPlant, PlantSampler
from epcjax.control.loop import rest_state
from epcjax.models import make_model
from epcjax.params import IC2_BOX, default_params, replace

KEY = jax.random.PRNGKey(7)


def _state(model: str):
    plant = make_model(model)
    return plant, jnp.concatenate([rest_state(plant, 4e-3), jnp.zeros(4)])


def test_noise_wraps_any_sensor_and_stays_inside_the_table_2_7_amplitudes():
    plant, y = _state("m0")
    ideal = IdealSensor()(plant, y, KEY, ClutchCore(model="m0").default_params())
    np.testing.assert_array_equal(ideal["i"], y[jnp.array([0, 3, 6, 9])])
    assert float(ideal["x"]) == float(y[plant.state_names.index("x_pst")])
    params = ClutchCore(model="m0").default_params()
    exact = UniformNoise(IdealSensor())(plant, y, KEY, params)  # noise = 0 (the default): exact
    for k in ideal:
        np.testing.assert_array_equal(exact[k], ideal[k])
    amp = dict(x=NOISE_AMPLITUDE["x"], p=NOISE_AMPLITUDE["p"], U=NOISE_AMPLITUDE["U_sup"], i=NOISE_AMPLITUDE["i"])
    noisy = params.replace(noise=1.0)
    once = UniformNoise(IdealSensor())(plant, y, KEY, noisy)
    twice = UniformNoise(UniformNoise(IdealSensor()))(plant, y, KEY, noisy)
    for k, a in amp.items():
        d1, d2 = np.abs(np.asarray(once[k] - ideal[k])), np.abs(np.asarray(twice[k] - ideal[k]))
        assert np.all(d1 <= a) and np.all(d1 > 0), k
        assert np.all(d2 <= 2 * a), k
        assert not np.array_equal(once[k], twice[k]), k  # the inner wrapper draws its own noise
    assert float(once["p_sup"]) == float(ideal["p_sup"])  # the supply pressure is exact
    plant1, y1 = _state("m1")
    assert "i" not in UniformNoise(IdealSensor())(plant1, y1, KEY, noisy)  # no currents on M1


class DoubledVolume(PlantSampler):
    """A user sampler: the nominal plant with twice the dead volume."""

    def __call__(self, key, params):
        return replace(params.plant, V_d=2.0 * params.plant.chamber.V_d)


def test_domain_randomisation_wraps_any_sampler():
    params = ClutchCore(model="m1").default_params()
    nominal = params.plant
    assert eqx.tree_equal(DomainRandomisation(NominalPlant())(KEY, params), nominal)  # randomize = 0
    # around the inner sampler's plant: at 0 its plant, at 1 inside rel_box around its V_d
    wrapped = DomainRandomisation(DoubledVolume())
    assert float(wrapped(KEY, params).chamber.V_d) == float(2.0 * nominal.chamber.V_d)
    full = params.replace(randomize=1.0)
    keys = jax.random.split(KEY, 64)
    v = np.array([float(wrapped(k, full).chamber.V_d) for k in keys[:16]]) / float(2.0 * nominal.chamber.V_d)
    lo, hi = np.asarray(params.rel_box[0])
    assert np.all((v >= lo) & (v <= hi)) and np.ptp(v) > 0.1 * (hi - lo)
    p = DomainRandomisation(NominalPlant())(keys[0], full)
    for name, (a, b) in IC2_BOX.items():
        assert a <= float(getattr(p.disturbances, name)) <= b, name


def test_the_core_composes_its_sensor_and_plant_sampler():
    """Reset only (no plant solve): the default core honours ``noise``/``randomize``, a core with
    the bare pieces ignores them."""
    default = ClutchCore(model="m2", action="sigma")
    bare = ClutchCore(model="m2", action="sigma", sensor=IdealSensor(), plant_sampler=NominalPlant())
    assert default != bare and default == ClutchCore(model="m2", action="sigma")
    params = default.default_params()
    loud = params.replace(noise=1.0, randomize=1.0)
    out = {}
    for name, core in (("default", default), ("bare", bare)):
        reset = jax.jit(core.reset)
        out[name] = [reset(KEY, p) for p in (params, loud)]
    (o0, s0), (o1, s1) = out["default"]
    (b0, t0), (b1, t1) = out["bare"]
    np.testing.assert_array_equal(o0, b0)  # same numbers with default settings
    assert eqx.tree_equal(s0.plant, t0.plant)
    assert not np.array_equal(o0, o1) and not eqx.tree_equal(s0.plant, s1.plant)
    np.testing.assert_array_equal(b0, b1)  # the bare pieces ignore noise and randomize
    assert eqx.tree_equal(t0.plant, t1.plant)
    assert eqx.tree_equal(t1.plant, default_params("m2"))


class Countdown(Environment):
    """A toy env: the state counts up by the action; the episode ends when it reaches 3."""

    def reset(self, key, params):
        s = jax.random.randint(key, (), 0, 2)
        return -s, s

    def transition(self, key, state, action, params):
        s = state + action
        done = s >= 3
        return s * 10, s, -s.astype(float), done, jnp.asarray(False), dict(done=done, final_obs=s * 10)


def test_step_is_transition_plus_the_same_step_auto_reset():
    env = Countdown()
    key = jax.random.PRNGKey(3)
    state = jnp.asarray(1)
    obs, s, r, te, tr, info = env.step(key, state, 1, None)  # 2: not done
    assert (int(obs), int(s), float(r), bool(te)) == (20, 2, -2.0, False)
    obs, s, r, te, tr, info = env.step(key, s, 5, None)  # 7: done, reset in the same step
    o_reset, s_reset = env.reset(jax.random.split(key)[1], None)
    assert (int(obs), int(s)) == (int(o_reset), int(s_reset))
    assert (float(r), bool(te), int(info["final_obs"])) == (-7.0, True, 70)  # the ending transition's
    # vmapped: each lane resets on its own
    keys = jax.random.split(key, 2)
    obs, s, r, te, *_ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(keys, jnp.array([0, 2]), jnp.array([1, 1]), None)
    assert int(s[0]) == 1 and not bool(te[0]) and bool(te[1]) and int(obs[0]) == 10

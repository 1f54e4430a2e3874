"""The action codings of `envs.actions`: each decode against a hand-computed expectation, the
string edge, and a user-defined `ActionCoding` driving `ClutchCore`."""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epcjax  # noqa: F401  (float64)
from envs.actions import (ActionCoding, Context, Decoded, Discrete, Duty, Flow, Sigma, Signed, as_coding, flow_to_duty,
                          pwm_command)  # fmt: skip
from envs.jit import jit
from envs.core import TS, ClutchCore
from epcjax.control.base import flow_limits
from epcjax.models import make_model
from epcjax.params import default_params

PLANT = default_params("m1")
A_S, A_B = float(PLANT.small.A_eff), float(PLANT.big.A_eff)
MEAS = dict(x=5e-3, p=2e5, p_sup=9.5e5, U=24.0)
CTX = Context(MEAS, PLANT, "m1", True)


def _np(d: Decoded):
    return jax.tree_util.tree_map(np.asarray, d._replace(sigma=0.0 if d.sigma is None else d.sigma))


def test_signed_opens_the_small_valve_first_up_to_its_area_share():
    share = A_S / (A_S + A_B)
    cases = {  # a -> duties [sl, bl, se, be]
        0.5 * share: [0.5, 0, 0, 0],
        share: [1, 0, 0, 0],
        share + 0.25 * (1 - share): [1, 0.25, 0, 0],
        1.0: [1, 1, 0, 0],
        -0.5 * share: [0, 0, 0.5, 0],
        -(share + 0.5 * (1 - share)): [0, 0, 1, 0.5],
        0.0: [0, 0, 0, 0],
        3.0: [1, 1, 0, 0],  # clipped to 1
    }
    for a, want in cases.items():
        d = _np(Signed().decode(np.array([a]), CTX))
        np.testing.assert_allclose(d.duty, want, atol=1e-12, err_msg=f"a = {a}")
        assert not d.ic1 and not d.bad
        np.testing.assert_allclose(d.applied, [np.clip(a, -1, 1)])
    # the PWM command: open where the duty is > 0, closed after duty x Ts on the 1 us grid
    d = _np(Signed().decode(np.array([share + 0.2 * (1 - share)]), CTX))
    np.testing.assert_array_equal(d.command.on, [1, 1, 0, 0])
    np.testing.assert_allclose(d.command.t_off, [TS, 1e-3, 0, 0], atol=1e-15)


def test_duty_projection_keeps_the_direction_with_the_larger_commanded_area():
    assert A_B > 2 * A_S  # the cases below rely on the big valve's area
    cases = [  # (duties, kept direction): decided on a_s A_s + a_b A_b, not on the duty sums
        ([0.6, 0.0, 0.0, 0.5], "exhaust"),  # 0.6 A_s < 0.5 A_b
        ([0.0, 0.2, 1.0, 0.0], "load"),  # 0.2 A_b > 1.0 A_s
        ([0.3, 0.0, 0.3, 0.0], "load"),  # a tie keeps the load direction
        ([1.0, 1.0, 0.1, 0.0], "load"),
    ]
    for a, kept in cases:
        d = _np(Duty().decode(np.array(a), CTX))
        mask = np.array([1, 1, 0, 0]) if kept == "load" else np.array([0, 0, 1, 1])
        np.testing.assert_array_equal(d.duty, np.array(a) * mask, err_msg=str(a))
        np.testing.assert_array_equal(d.applied, d.duty)  # the projected duty is what is observed
        assert d.ic1 and not d.bad
    d = _np(Duty().decode(np.array([0.4, 0.0, 0.0, 0.0]), CTX))  # one direction: untouched
    np.testing.assert_array_equal(d.duty, [0.4, 0, 0, 0])
    assert not d.ic1
    d = _np(Duty().decode(np.array([np.nan, -1.0, 0.2, 2.0]), CTX))  # NaN -> 0, clipped to [0, 1]
    np.testing.assert_array_equal(d.duty, [0, 0, 0.2, 1.0])
    assert d.bad and not d.ic1


def test_discrete_holds_a_fig_5_8_combination_and_flags_invalid_indices():
    for a, on, bad in [(3, [1, 1, 0, 0], False), (6, [0, 0, 1, 1], False), (2.6, [1, 1, 0, 0], False),
                       (7, [0, 0, 1, 1], True), (-1, [0, 0, 0, 0], True)]:  # fmt: skip
        d = _np(Discrete().decode(np.asarray(a), CTX))
        np.testing.assert_array_equal(d.command.on, on, err_msg=str(a))
        np.testing.assert_array_equal(d.command.t_off, np.array(on) * TS)
        np.testing.assert_array_equal(d.applied, on)
        assert bool(d.bad) == bad
    assert Discrete.n_discrete == 7 and Discrete().is_discrete and not Duty().is_discrete


def test_sigma_and_flow_scale_to_the_pressure_dependent_limits():
    lo, hi = (float(v) for v in flow_limits(make_model("m2"), MEAS["p"], MEAS["p_sup"]))
    assert lo < 0 < hi
    ctx2 = Context(MEAS, default_params("m2"), "m2", True)
    for a, want in [(0.5, 0.5 * hi), (-0.25, 0.25 * lo), (1.7, hi)]:
        d = _np(Sigma().decode(np.array([a]), ctx2))
        np.testing.assert_allclose(d.sigma, want, rtol=1e-12)
        np.testing.assert_array_equal(d.command.on, np.zeros(4))  # M2: no valves
    # flow on proportional M1: the duties of `flow_to_duty`, small valve first
    d = _np(Flow().decode(np.array([0.05]), Context(MEAS, PLANT, "m1", False)))
    np.testing.assert_allclose(d.sigma, 0.05 * hi, rtol=1e-12)
    np.testing.assert_allclose(d.duty, np.asarray(flow_to_duty(0.05 * hi, MEAS["p"], MEAS["p_sup"])))
    assert d.duty[0] > 0 and d.duty[1] == 0 and d.duty[2:].sum() == 0
    # flow on PWM M1: the dynamic decomposition's command, a load pulse
    d = _np(Flow().decode(np.array([0.5]), CTX))
    assert d.command.on[:2].sum() > 0 and d.command.on[2:].sum() == 0


def test_flow_modulate_is_the_identity_without_a_pulse_fraction():
    class P:
        pulse_fraction = jnp.asarray(0.0)

    a, debt = Flow().modulate(np.array([0.3]), CTX, jnp.asarray(0.0), P())
    np.testing.assert_array_equal(np.asarray(a), [0.3])
    assert float(debt) == 0.0
    a, debt = Duty().modulate("anything", CTX, 1.5, P())  # the base: untouched
    assert a == "anything" and debt == 1.5


def test_names_are_the_edge_and_turn_into_codings():
    for name, cls in [("sigma", Sigma), ("duty", Duty), ("discrete", Discrete), ("signed", Signed), ("flow", Flow)]:
        c = as_coding(name)
        assert type(c) is cls and c.name == name and c == cls() and as_coding(c) is c
    assert ClutchCore(model="m1", action="signed") == ClutchCore(model="m1", action=Signed())
    assert hash(ClutchCore(model="m1", action="signed")) == hash(ClutchCore(model="m1", action=Signed()))
    assert ClutchCore(model="m1", action="signed") != ClutchCore(model="m1", action="flow")
    with pytest.raises(ValueError, match="action must be one of"):
        ClutchCore(model="m1", action="pressure")
    with pytest.raises(ValueError, match=r"not available on M1; allowed: \('duty', 'discrete', 'signed', 'flow'\)"):
        ClutchCore(model="m1", action=Sigma())
    with pytest.raises(TypeError):
        ActionCoding()  # abstract


class LoadOnly(ActionCoding):
    """A user coding: a in [0, 1] is the small load valve's duty, nothing else opens."""

    name: ClassVar[str] = "load_only"
    models: ClassVar[tuple[str, ...]] = ("m1",)
    dim: ClassVar[int] = 1
    low: ClassVar[np.ndarray] = np.zeros(1)
    high: ClassVar[np.ndarray] = np.ones(1)
    applied_names: ClassVar[tuple[str, ...]] = ("duty_sl",)

    def decode(self, action, ctx: Context) -> Decoded:
        a, bad = self.clip(action)
        duty = jnp.concatenate([a, jnp.zeros(3)])
        return Decoded(None, pwm_command(duty), duty, a, jnp.asarray(False), bad)


def test_a_user_defined_coding_drives_the_core(short_ref):
    from envs.gym_env import action_space

    core = ClutchCore(model="m1", action=LoadOnly())
    assert core.action.name == "load_only" and core.action_dim == 1 and core.n_discrete is None
    assert core.obs_names()[-1] == "prev_duty_sl" and core.obs_dim == len(core.obs_names())
    assert action_space(core).shape == (1,)
    with pytest.raises(ValueError, match="not available on M0"):
        ClutchCore(model="m0", action=LoadOnly())
    params = core.default_params(ref_mode="custom", custom_ref=short_ref(5e-3), max_steps=10)

    def run(key):
        obs, s = core.reset(key, params)

        def body(s, a):
            _, s1, r, _, _, info = core.transition(key, s, a, params)
            return s1, (info["valves_on"], info["p_ch"], s1.prev_action, r)

        return s.y[0], jax.lax.scan(body, s, jnp.array([[0.5], [1.0], [0.0]]))[1]

    # compiled with XLA's backend optimisation off: this short run is mostly compilation
    p0, (on, p_ch, prev, r) = jax.tree_util.tree_map(np.asarray, jit(run, fast_compile=True)(jax.random.PRNGKey(0)))
    np.testing.assert_array_equal(on, [[1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]])
    np.testing.assert_array_equal(prev, [[0.5], [1.0], [0.0]])
    assert p_ch[0] > p0 and p_ch[1] > p_ch[0]  # the load valve fills the chamber
    assert np.all(np.isfinite(r))

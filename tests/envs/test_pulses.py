"""The sigma-delta modulator of the ``"flow"`` action (`EnvParams.pulse_fraction`) in the M1 env:
chatter cancels instead of actuating, the debt closes the mass balance, 0 is the plain path."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.core import TS, ClutchCore
from epcjax.control.base import flow_limits
from epcjax.models import make_model

N = 30


@pytest.fixture(scope="module")
def flow_env(short_ref):
    """(core, params, run(actions, params) -> per-interval logs) on M1 with the flow action."""
    core = ClutchCore(model="m1", action="flow")
    params = core.default_params(ref_mode="custom", custom_ref=short_ref(5e-3), max_steps=N + 10)

    @jax.jit
    def run(actions, params):
        obs, s0 = core.reset(jax.random.PRNGKey(0), params)

        def body(s, a):
            p_meas, p_sup = s.meas[1], s.meas[2]
            _, s1, _, _, _, info = core.transition(jax.random.PRNGKey(1), s, a, params)
            lo, hi = flow_limits(make_model("m2"), p_meas, p_sup)
            a0 = jnp.clip(jnp.nan_to_num(a[0]), -1.0, 1.0)
            demand = jnp.where(a0 >= 0, a0 * hi, -a0 * lo)
            return s1, dict(act=info["actuations"], sigma=info["sigma"], debt=s1.flow_debt, demand=demand,
                            bad=info["bad_action"], valves=info["valves_on"], hi=hi, lo=lo)  # fmt: skip

        return jax.lax.scan(body, s0, actions)[1]

    return core, params, run


def test_alternating_small_demands_cancel_instead_of_actuating(flow_env):
    core, params, run = flow_env
    plain = jax.tree_util.tree_map(np.asarray, run(jnp.zeros((N, 1)), params))
    hi, lo = plain["hi"][0], plain["lo"][0]  # the limits at rest (no valve opens: they stay)
    # +-5 % of the fill limit's mass per interval, alternating (the SMC's chatter at a hold)
    chatter = jnp.asarray([[0.05] if k % 2 == 0 else [-0.05 * hi / -lo] for k in range(N)])
    plain = jax.tree_util.tree_map(np.asarray, run(chatter, params))
    pulsed = jax.tree_util.tree_map(np.asarray, run(chatter, params.replace(pulse_fraction=0.1)))
    assert plain["act"].sum() >= N - 2  # a valve pulse nearly every interval without the modulator
    assert plain["debt"].max() == 0.0 and plain["debt"].min() == 0.0
    assert pulsed["act"].sum() == 0  # the +-5 % demands net out in the debt
    assert np.all(np.abs(pulsed["debt"]) <= 0.1 * TS * np.maximum(pulsed["hi"], -pulsed["lo"]) + 1e-15)


def test_the_debt_closes_the_mass_balance_and_pulses_are_merged(flow_env):
    core, params, run = flow_env
    small = jnp.full((N, 1), 0.02)
    plain = jax.tree_util.tree_map(np.asarray, run(small, params))
    pulsed = jax.tree_util.tree_map(np.asarray, run(small, params.replace(pulse_fraction=0.1)))
    # commanded + still owed = demanded, summed over the episode [kg]
    np.testing.assert_allclose(TS * pulsed["sigma"].sum() + pulsed["debt"][-1], TS * pulsed["demand"].sum(), rtol=1e-9)
    assert 0 < pulsed["act"].sum() <= plain["act"].sum() / 3  # a 2 % demand fires every ~5th interval
    # fraction 0 bypasses the modulator: the decoded flow is the demand bit for bit (through the
    # modulator it would differ in the last bits: (debt + sigma Ts) / Ts != sigma)
    np.testing.assert_array_equal(plain["sigma"], plain["demand"])


def test_nan_actions_are_counted_close_the_valves_and_leave_the_debt_alone(flow_env):
    """A NaN action is reported (``bad_action`` on exactly the NaN intervals), commands no flow
    and no valve there, and leaves the modulator's debt as it was. (The observation is cleaned
    by design, so its finiteness is not evidence and is not asserted.)

    Mutations run (each alone, in a scratch copy of the package; unmutated the test passes):
    * `ActionCoding.clip` without ``a = jnp.where(jnp.isfinite(a), a, 0.0)`` (the NaN flagged but
      passed on to the decoder): fails at the sigma check, sigma NaN on all 10 NaN intervals;
    * `ActionCoding.clip` with ``bad = jnp.asarray(False)`` (replaced by 0 but not flagged): fails
      at the ``bad`` check, 10 of 30 intervals mismatched (exactly the NaN ones);
    * `Flow.modulate` without its finiteness guard (``a0 = jnp.clip(a[0], -1, 1)``, ``on =
      pulse_fraction > 0``): the modulator turns the NaN into a finite action, so ``bad`` is never
      raised: fails at the ``bad`` check, 10 of 30 mismatched;
    * `Flow.modulate` charging the debt with the NaN (``a0`` unguarded, the debt updated wherever
      pulse_fraction > 0, the action path unchanged): the debt is NaN from the first NaN interval
      on and no finite demand pulses again: fails at the non-vacuity check (0 actuations on the
      finite intervals), before the debt comparison is reached;
    * the same with the NaN charged as a finite 1 % demand (``jnp.where(ok, a[0], 0.01)``): every
      check passes but the debt comparison, which fails on all 10 NaN intervals."""
    core, params, run = flow_env
    acts = jnp.asarray([[0.02], [jnp.nan], [0.02]] * 10)
    out = jax.tree_util.tree_map(np.asarray, run(acts, params.replace(pulse_fraction=0.1)))
    nan_steps = np.arange(N) % 3 == 1
    np.testing.assert_array_equal(out["bad"], nan_steps)
    assert np.all(out["sigma"][nan_steps] == 0.0) and np.all(out["act"][nan_steps] == 0)
    assert np.all(out["valves"][nan_steps] == 0.0)
    assert out["act"][~nan_steps].sum() > 0  # the finite demands do pulse (the check is not vacuous)
    np.testing.assert_array_equal(out["debt"][nan_steps], out["debt"][np.roll(nan_steps, -1)])


@pytest.mark.parametrize("bad", [-0.1, 1.5, np.nan])
def test_pulse_fraction_outside_its_range_is_refused(flow_env, bad):
    core, params, _ = flow_env
    with pytest.raises(ValueError, match="pulse_fraction must lie in"):
        params.replace(pulse_fraction=bad)


class _Unmodulated(ClutchCore):
    """The env without the modulator's code path at all (what pulse_fraction = 0 must equal)."""

    def _modulate(self, action, meas, debt, params):
        return action, debt


def test_pulse_fraction_zero_is_bitwise_the_plain_path(flow_env):
    core, params, _ = flow_env
    plain = _Unmodulated(model="m1", action="flow")

    def rollout(c):
        @jax.jit
        def run(actions):
            obs, s = c.reset(jax.random.PRNGKey(0), params)

            def body(s, a):
                obs, s1, r, _, _, info = c.transition(jax.random.PRNGKey(1), s, a, params)
                return s1, (obs, r, s1.y, info["sigma"], info["t_off"])

            return jax.lax.scan(body, s, actions)[1]

        return run

    acts = jax.random.uniform(jax.random.PRNGKey(3), (N, 1), minval=-1.0, maxval=1.0) ** 3  # many small ones
    for a, b in zip(rollout(core)(acts), rollout(plain)(acts)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

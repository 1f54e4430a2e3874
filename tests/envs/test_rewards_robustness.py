"""Reward decomposition, IC1 enforcement, action clipping, solver failures and seeding on the
M1 env (duty action); all on the session's compiled step (new leaves do not recompile)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from envs.core import ClutchCore


@pytest.fixture(scope="module")
def m1(m1_env, short_ref):
    """(env, state at rest at 5 mm, step(state, action, params) -> (obs, state, reward, info))."""
    env = m1_env
    env.params = env.params.replace(ref_mode="custom", custom_ref=short_ref(5e-3), max_steps=40)
    env.reset(seed=0)
    s0 = env.state
    key = jax.random.PRNGKey(1)

    def step(state, a, params=None):
        _, obs, st2, r, te, tr, info = env._keyed_step(key, state, np.asarray(a, float), env.params if params is None else params)
        return np.asarray(obs), st2, float(r), {k: np.asarray(v) for k, v in info.items()}

    return env, s0, step


def _terms(info):
    return float(info["reward_track"] + info["reward_act"] + info["reward_air"] + info["reward_ic1"] + info["reward_band"]
                 + info["reward_over"])


def test_reward_is_the_sum_of_its_terms_and_each_term_responds(m1):
    env, s0, step = m1
    p = env.params
    _, _, r_closed, i_closed = step(s0, [0, 0, 0, 0])
    _, _, r_sl, i_sl = step(s0, [1, 0, 0, 0])
    _, _, r_both, i_both = step(s0, [1, 1, 0, 0])
    _, _, r_ex, i_ex = step(s0, [0, 0, 1, 0])
    for r, i in ((r_closed, i_closed), (r_sl, i_sl), (r_both, i_both), (r_ex, i_ex)):
        assert r == pytest.approx(_terms(i), abs=1e-12)
    # R7: one cost per valve switched on
    assert (i_closed["actuations"], i_sl["actuations"], i_both["actuations"], i_ex["actuations"]) == (0, 1, 2, 1)
    assert i_both["reward_act"] == pytest.approx(-2 * float(p.w_act))
    # R8: air through the load valves only, more with both open
    assert i_closed["air_kg"] == 0 and i_ex["air_kg"] == 0
    assert 0 < i_sl["air_kg"] < i_both["air_kg"]
    assert i_both["reward_air"] == pytest.approx(-float(p.w_air) * 1e3 * float(i_both["air_kg"]))
    # the weights scale their terms
    _, _, _, i2 = step(s0, [1, 1, 0, 0], p.replace(w_act=2 * float(p.w_act), w_air=0.0))
    assert i2["reward_act"] == pytest.approx(2 * i_both["reward_act"])
    assert i2["reward_air"] == 0.0


def test_the_band_term_costs_the_excess_beyond_4_percent_once_the_reference_settled(m1):
    """w_band x max(|e| - 4 %, 0) with the piston 1 mm (10 % of X100) off a constant reference
    at t = 0.5 s; nothing inside the first 0.3 s of an episode (no settled reference yet) or
    with w_band = 0 (the default)."""
    env, s0, step = m1
    p = env.params.replace(w_band=2.0)
    ix = env.core.plant_model(s0.plant).state_names.index("x_pst")
    off = eqx.tree_at(lambda s: (s.k, s.y), s0, (jnp.asarray(100, jnp.int32), s0.y.at[ix].add(1e-3)))
    _, _, r, i = step(off, [0, 0, 0, 0], p)
    e = float(i["tracking_error"])
    assert abs(e) > 0.08
    assert float(i["reward_band"]) == pytest.approx(-2.0 * (abs(e) - 0.04), rel=1e-12)
    assert r == pytest.approx(_terms(i), abs=1e-12)
    early = eqx.tree_at(lambda s: s.k, off, jnp.asarray(10, jnp.int32))
    assert float(step(early, [0, 0, 0, 0], p)[3]["reward_band"]) == 0.0
    assert float(step(off, [0, 0, 0, 0])[3]["reward_band"]) == 0.0


def test_the_overshoot_term_charges_the_growth_of_the_segments_peak_once(m1):
    """A reference that jumped down from 6 mm to 5.2 mm at 10 ms, the piston at rest at 5 mm:
    2 % of X100 past it. The first interval is charged w_over (100 o)^2 (o from the info's x_ref
    and x_pst), the next one only the peak's growth (nothing while the piston rests), and the
    term is 0 with w_over = 0 (the default)."""
    from epcjax.control.sequences import N_SEGMENTS, Reference

    env, s0, step = m1
    p = env.params.replace(w_over=2.0)
    t = [0.0, 0.01] + [2.0 + i for i in range(N_SEGMENTS - 2)]
    down = Reference(np.asarray(t), np.asarray([6e-3] + [5.2e-3] * (N_SEGMENTS - 1)), np.zeros(N_SEGMENTS), horizon=1.0)
    at = eqx.tree_at(lambda s: (s.ref, s.k), s0, (down, jnp.asarray(4, jnp.int32)))
    _, s1, r1, i1 = step(at, [0, 0, 0, 0], p)
    o = (float(i1["x_ref"]) - float(i1["x_pst"])) / 1e-2
    assert o == pytest.approx(0.02, abs=1e-4)
    assert float(i1["reward_over"]) == pytest.approx(-2.0 * (100 * o) ** 2, rel=1e-9)
    assert r1 == pytest.approx(_terms(i1), abs=1e-12)
    assert float(s1.overshoot_peak) == pytest.approx(o, rel=1e-12)
    _, _, _, i2 = step(s1, [0, 0, 0, 0], p)
    assert abs(float(i2["reward_over"])) < 1e-3 * abs(float(i1["reward_over"]))
    assert float(step(at, [0, 0, 0, 0])[3]["reward_over"]) == 0.0


def test_holding_a_valve_open_is_not_a_new_actuation(m1):
    env, s0, step = m1
    _, s1, _, i1 = step(s0, [1, 0, 0, 0])
    _, s2, _, i2 = step(s1, [1, 0, 0, 0])  # still open across the interval boundary
    _, _, _, i3 = step(s1, [0.5, 0, 0, 0])  # ... also when it closes inside the next interval
    _, s4, _, _ = step(s0, [0.5, 0, 0, 0])
    _, _, _, i5 = step(s4, [0.5, 0, 0, 0])  # closed at 2.5 ms, opened again at the next t_k
    assert (int(i1["actuations"]), int(i2["actuations"]), int(i3["actuations"]), int(i5["actuations"])) == (1, 0, 0, 1)
    assert int(i2["episode_actuations"]) == 1


def _constant_ref(level):
    from epcjax.control.sequences import N_SEGMENTS, Reference

    return Reference(np.arange(N_SEGMENTS, dtype=float), np.full(N_SEGMENTS, level), np.zeros(N_SEGMENTS), horizon=1.0)


def test_tracking_term_penalises_positive_errors_w_pos_times_more(m1):
    env, s0, step = m1
    d = 1e-3
    hi = eqx.tree_at(lambda s: s.ref, s0, _constant_ref(5e-3 + d))  # x_ref > x_pst: e > 0
    lo = eqx.tree_at(lambda s: s.ref, s0, _constant_ref(5e-3 - d))
    _, _, _, i_hi = step(hi, [0, 0, 0, 0])
    _, _, _, i_lo = step(lo, [0, 0, 0, 0])
    assert i_hi["tracking_error"] > 0 > i_lo["tracking_error"]
    e_hi, e_lo = abs(float(i_hi["tracking_error"])), abs(float(i_lo["tracking_error"]))
    assert i_hi["reward_track"] / i_lo["reward_track"] == pytest.approx(float(env.params.w_pos) * e_hi / e_lo, rel=1e-9)


def test_ic1_is_enforced_by_projection_and_counted(m1):
    env, s0, step = m1
    _, s1, r, info = step(s0, [0.6, 0.0, 0.4, 0.0])  # load and exhaust together: IC1 violated
    assert bool(info["ic1_violation"]) and int(info["episode_ic1"]) == 1 == int(s1.n_ic1)
    np.testing.assert_array_equal(info["valves_on"], [1, 0, 0, 0])  # the larger flow area is kept
    assert info["reward_ic1"] == pytest.approx(-float(env.params.w_ic1))
    _, _, _, ok = step(s0, [0.6, 0.0, 0.0, 0.0])
    assert not bool(ok["ic1_violation"])
    assert float(info["x_pst"]) == pytest.approx(float(ok["x_pst"]), abs=1e-12)  # same physics as the projection


def test_out_of_range_actions_are_clipped_and_nan_closes_the_valves(m1):
    env, s0, step = m1
    _, _, _, a = step(s0, [3.0, -1.0, -2.0, 0.0])
    _, _, _, b = step(s0, [1.0, 0.0, 0.0, 0.0])
    assert float(a["x_pst"]) == float(b["x_pst"]) and not bool(a["bad_action"])
    _, _, _, c = step(s0, [np.nan, 0.0, 0.0, 0.0])
    assert bool(c["bad_action"]) and int(c["actuations"]) == 0


def test_solver_failure_is_reported_truncates_and_holds_the_state(m2_env):
    """A NaN entering the plant (V_d = NaN) is reported, not cleaned: the solver really fails on
    it (its own result code or a non-finite state, solved directly), the env's info says
    ``failure``, the episode is truncated (not terminated), and the state is held at its previous
    value, bit for bit. A healthy step from the same state changes the state and reports no
    failure (so "held" is not vacuous). The env cleans its observation and reward by design
    (``nan_to_num``/``clip``), so finiteness of those is no evidence and is not asserted.

    Caught: the env cleaning the plant's NaN before judging it (``_advance`` returning
    ``nan_to_num`` of its state with code 0: ``failure`` false), the hold removed (``y1`` not
    replaced on failure: the held-state check fails), and failure not truncating.
    """
    import epcjax

    env = m2_env
    env.reset(seed=0)
    good = env.state
    bad = eqx.tree_at(lambda s: s.plant.chamber.V_d, good, np.nan)  # a plant that cannot be integrated
    # the solver itself, on the same plant: it fails (result code) or returns a non-finite state
    raw = epcjax.solve(epcjax.make_model("m2", params=bad.plant), epcjax.DutySchedule.constant([1.0, 1.0, 0.0, 0.0]),
                       np.asarray(good.y)[:3], 0.005, n_save=2, throw=False)  # fmt: skip
    assert int(raw.result_code) != 0 or not np.all(np.isfinite(np.asarray(raw.y)))
    key = jax.random.PRNGKey(0)
    _, _, ok_state, _, te0, tr0, ok = env._keyed_step(key, good, np.array([1.0]), env.params)
    assert not bool(ok["failure"]) and not bool(tr0) and not bool(ok_state.failed)
    assert float(ok["p_ch"]) != float(np.asarray(good.y)[1])  # the healthy step moves the plant
    _, obs, s1, r, te, tr, info = env._keyed_step(key, bad, np.array([1.0]), env.params)
    assert bool(info["failure"]) and bool(info["done"]) and bool(tr) and not bool(te)
    assert int(info["episode_length"]) == int(bad.k) + 1
    # the interval's end state is the held one, bit for bit (the step then auto-resets: s1 is the
    # next episode's first state, so the held state is read from the interval's info)
    names = list(epcjax.make_model("m2").state_names)
    y_bad = np.asarray(bad.y)
    assert float(info["x_pst"]) == float(y_bad[names.index("x_pst")])
    assert float(info["p_ch"]) == float(y_bad[names.index("p_ch")])
    np.testing.assert_array_equal(np.asarray(info["x_fine"]), y_bad[names.index("x_pst")])
    assert float(info["air_kg"]) == 0.0  # no mass metered through a held interval
    # through the gymnasium API: truncated, not terminated, info["failure"]
    env._state = bad
    obs, r, te, tr, info = env.step(np.array([1.0], np.float32))
    assert tr and not te and info["failure"]
    env.reset(seed=0)


def test_seeding_is_reproducible(m1_env):
    env = m1_env
    p0 = env.params
    env.params = p0.replace(ref_mode="random", noise=1.0)
    try:
        runs = []
        for seed in (3, 3, 4):
            o, _ = env.reset(seed=seed)
            traj = [o]
            for _ in range(3):
                traj.append(env.step(np.array([0.3, 0, 0, 0], np.float32))[0])
            runs.append(np.stack(traj))
        np.testing.assert_array_equal(runs[0], runs[1])
        assert not np.allclose(runs[0], runs[2])
    finally:
        env.params = p0


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-2.0, 3.0), min_size=4, max_size=4))
@example([0.0, 2.2250738585e-313, 0.0, 1.0])  # a subnormal duty (found by hypothesis)
@example([0.0, 2.2250738585072014e-308, 0.0, 1.0])  # smallest normal duty: its flow area underflows (found by hypothesis)
def test_duty_decoding_always_satisfies_ic1_and_the_box(a):
    core = ClutchCore(model="m1", action="duty")
    from epcjax.params import default_params

    meas = dict(x=5e-3, p=2e5, p_sup=9.5e5, U=24.0)
    _, cmd, duty, applied, ic1, bad = core.decode_action(np.asarray(a), meas, default_params("m1"))
    duty = np.asarray(duty)
    assert np.all((duty >= 0) & (duty <= 1))
    assert not (duty[:2].sum() > 0 and duty[2:].sum() > 0)  # IC1: never load and exhaust together
    # in JAX's arithmetic: XLA on the CPU flushes subnormals to zero, so a duty of 1e-313 is no duty
    # there, while NumPy would keep it
    c = jnp.clip(jnp.asarray(a, dtype=float), 0, 1)
    # IC1 is flagged iff both directions are commanded (a positive duty on a load and an exhaust
    # valve), also where duty x flow area underflows (2.2e-308)
    assert bool(ic1) == bool(jnp.any(c[:2] > 0) & jnp.any(c[2:] > 0))
    assert bool(cmd.ic1_ok())

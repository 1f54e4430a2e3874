"""`epcjax.solvers._waveform.split_interval` (M0's valve blocks apart from the chamber/piston block) against a
tight monolithic solve, the mass balance of its meters, failure reporting and input checks.

One compilation of each: the split interval (tolerances are traced leaves) and the monolithic
reference (`epcjax.solve` at 1e-9, 1e-4 under the same compilation)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epcjax
from epcjax.control.loop import ValveCommand, rest_state
from epcjax.solvers._waveform import grid_intervals, hermite, split_interval

TS = 5e-3
N_SUB = 5
LANES = 8


def _cfg(tol, **kw):
    return epcjax.SolverConfig(**{**dict(solver="rodas5p", rtol=tol, atol=tol, dt0=1e-6, max_steps=16384), **kw})


@pytest.fixture(scope="session")
def split_fn(models):
    m0 = models["m0"]
    return jax.jit(jax.vmap(
        lambda y, on, t_off, cfg: split_interval(m0, on, t_off, y, TS, config=cfg, n_sub=N_SUB, meters=True),
        in_axes=(0, 0, 0, None),
    ))  # fmt: skip


@pytest.fixture(scope="session")
def mono_fn(models):
    m0 = models["m0"]
    ts = TS * jnp.arange(N_SUB) / N_SUB

    def one(y, on, t_off, cfg):
        sched = ValveCommand(on=on, t_off=t_off).to_schedule(0.0, TS)
        tr = epcjax.solve(m0, sched, y, TS, t0=0.0, ts=ts, config=cfg, throw=False)
        return tr.y_final, tr.y, tr.result_code

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, None)))


@pytest.fixture(scope="session")
def intervals(models, mono_fn):
    """Two consecutive intervals of random duties on LANES lanes (IC1: load or exhaust pair):
    the first from rest states, the second from the reference's end of the first, so that it
    starts with valves in mid-transient. Returns [(y0 (L, 16), on, t_off)] x 2."""
    m0 = models["m0"]
    rng = np.random.default_rng(11)
    x0 = rng.uniform(2e-3, 30e-3, LANES)
    y0 = np.stack([np.asarray(rest_state(m0, x)) for x in x0])
    y0[:, 13] *= rng.uniform(1.0, 3.0, LANES)  # pressurised chambers: the piston moves
    y0[:, 12] *= y0[:, 13] / np.asarray([rest_state(m0, x)[13] for x in x0])
    out = []
    for k in range(2):
        load = rng.uniform(size=LANES) < 0.5
        on = np.zeros((LANES, 4))
        on[load, :2] = rng.uniform(size=(load.sum(), 2)) < 0.8
        on[~load, 2:] = rng.uniform(size=((~load).sum(), 2)) < 0.8
        t_off = rng.uniform(0.2e-3, 1.2 * TS, (LANES, 4))  # some stay on to the end
        out.append((y0, on, t_off))
        y0 = np.asarray(mono_fn(jnp.asarray(y0), jnp.asarray(on), jnp.asarray(t_off), _cfg(1e-9))[0])
    return out


def _with_meters(y):
    return jnp.concatenate([jnp.asarray(y), jnp.zeros((y.shape[0], 4))], axis=1)


def _scaled(a, b):
    return np.abs(np.asarray(a) - np.asarray(b)) / np.asarray(epcjax.M0.state_scale)


def test_split_matches_a_tight_monolithic_solve(intervals, split_fn, mono_fn):
    """At 1e-6 the split interval agrees with the monolithic solve at 1e-9 to its splitting
    error, at the end and on the fine samples. That error: p_ch is held at its start value in
    the valve blocks, so a valve in flight at the interval's end whose pressure force changed
    (an exhaust valve closing on a falling p_ch) is off by ~1e-2 of its scale (measured 1.2e-2,
    12 um of its 1 mm stroke: bound 3e-2); the chamber and the piston stay within 36 Pa and
    0.07 um (measured; bounds 100 Pa, 1 um, 2e-3 scaled). At the env's 1e-4 the chamber/piston
    states are within 2x the monolithic solve's error at 1e-4 (measured 0.5-1x)."""
    moved = 0.0
    for y0, on, t_off in intervals:
        args = (jnp.asarray(y0), jnp.asarray(on), jnp.asarray(t_off))
        y_ref, fine_ref, c_ref = mono_fn(*args, _cfg(1e-9))
        assert np.all(np.asarray(c_ref) == 0)
        y1, fine = split_fn(_with_meters(y0), *args[1:], _cfg(1e-6))
        assert np.all(np.asarray(fine["result_code"]) == 0)
        assert np.max(np.abs(np.asarray(y1[:, 15] - y_ref[:, 15]))) < 1e-6  # x_pst [m]
        assert np.max(np.abs(np.asarray(y1[:, 13] - y_ref[:, 13]))) < 100.0  # p_ch [Pa]
        assert _scaled(y1[:, :16], y_ref)[:, 12:].max() < 2e-3  # the chamber/piston block (scaled)
        assert _scaled(y1[:, :16], y_ref).max() < 3e-2  # every state, the valves' too (scaled)
        e_fine = _scaled(np.asarray(fine["y"])[:, :, :16], fine_ref)
        assert e_fine.max() < 3e-2 and e_fine[:, :, 12:].max() < 2e-3  # the samples' times and order
        np.testing.assert_allclose(np.asarray(fine["y"])[:, 0, :16], y0, rtol=1e-15)  # the first sample is y0
        y_mono, _, _ = mono_fn(*args, _cfg(1e-4))
        y_s4, fine4 = split_fn(_with_meters(y0), *args[1:], _cfg(1e-4))
        assert np.all(np.asarray(fine4["result_code"]) == 0)
        assert _scaled(y_s4[:, :16], y_ref)[:, 12:].max() <= 2.0 * _scaled(y_mono, y_ref)[:, 12:].max()
        moved = max(moved, float(np.max(np.abs(np.asarray(y_ref[:, 13] - y0[:, 13])))))
    assert moved > 1e4  # the valves really move air: p_ch changes by > 0.1 bar


def test_meters_balance_the_chamber_mass(intervals, split_fn):
    """(2.63): m_ch(Ts) - m_ch(0) = meter_sl + meter_bl - meter_se - meter_be, integrated in one
    block: a linear invariant that the Rosenbrock steps keep to rounding."""
    y0, on, t_off = intervals[1]
    y1, _ = split_fn(_with_meters(y0), jnp.asarray(on), jnp.asarray(t_off), _cfg(1e-4))
    y1 = np.asarray(y1)
    dm = y1[:, 12] - y0[:, 12]
    net = y1[:, 16] + y1[:, 17] - y1[:, 18] - y1[:, 19]
    assert np.max(np.abs(net)) > 1e-6  # kg: real flows
    np.testing.assert_allclose(dm, net, rtol=1e-9, atol=1e-9 * np.max(np.abs(net)))


def test_failures_are_reported_not_hidden(intervals, split_fn):
    """A non-finite state and an unreachable tolerance give non-zero result codes (the env then
    truncates the episode), not a silent wrong answer."""
    y0, on, t_off = intervals[0]
    y = np.array(_with_meters(y0))
    y[0, 13] = np.nan
    _, fine = split_fn(jnp.asarray(y), jnp.asarray(on), jnp.asarray(t_off), _cfg(1e-4))
    codes = np.asarray(fine["result_code"])
    assert codes[0] != 0 and np.all(codes[1:] == 0)
    _, fine = split_fn(jnp.asarray(y[1:2].repeat(LANES, 0)), jnp.asarray(on), jnp.asarray(t_off), _cfg(1e-30))
    assert np.all(np.asarray(fine["result_code"]) != 0)


def test_hermite_interpolates_cubics_exactly():
    tg = jnp.linspace(0.0, TS, 9)
    f = lambda t: 3.0 - 2e3 * t + 4e5 * t**2 - 7e7 * t**3  # noqa: E731
    df = lambda t: -2e3 + 8e5 * t - 21e7 * t**2  # noqa: E731
    t = jnp.linspace(0.0, TS, 101)
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda s: hermite(s, tg, f(tg), df(tg)))(t)), np.asarray(f(t)),
                               rtol=1e-12, atol=1e-12)  # fmt: skip


def test_grid_contains_the_fine_samples():
    for n_sub in (1, 2, 5, 7, 64, 100):
        G = grid_intervals(n_sub)
        assert G >= 64 and G % n_sub == 0 and G - n_sub < 64


def test_bad_arguments_raise(models):
    m0 = models["m0"]
    y = np.asarray(rest_state(m0, 5e-3))
    on, t_off = np.zeros(4), np.zeros(4)
    with pytest.raises(ValueError, match="Rosenbrock solver"):
        split_interval(m0, on, t_off, y, TS, config=epcjax.SolverConfig(solver="kvaerno5"))
    with pytest.raises(ValueError, match=r"shape \(20,\)"):
        split_interval(m0, on, t_off, y, TS, config=_cfg(1e-4), meters=True)
    with pytest.raises(ValueError, match="sweeps must be >= 1"):
        split_interval(m0, on, t_off, y, TS, config=_cfg(1e-4), sweeps=0)
    with pytest.raises(ValueError, match="fixed_steps"):
        split_interval(m0, on, t_off, y, TS, config=_cfg(1e-4, fixed_steps=4))
    with pytest.raises(TypeError, match="M0"):
        split_interval(models["m1"], on, t_off, y[13:], TS, config=_cfg(1e-4))


def test_reverse_mode_gradient_matches_finite_differences(intervals, split_fn):
    """d sum p_ch(Ts) / d p_ch(0) through the split interval on vmapped lanes that take different
    step counts: reverse mode (the checkpointed loops, the default adjoint; compiled with XLA's reduced
    backend optimisation, it is mostly compilation) against central finite differences of
    the forward solve, and finite (the NaN case of vmapped reverse mode, test_fastpath.py)."""
    from envs.jit import jit

    y0, on, t_off = (jnp.asarray(a) for a in intervals[1])
    cfg = _cfg(1e-6)

    def total(y):
        y1, fine = split_fn(y, on, t_off, cfg)
        return jnp.sum(y1[:, 13]), fine["num_steps"]

    y = _with_meters(y0)
    g_rev = np.asarray(jit(jax.grad(lambda y: total(y)[0]), fast_compile=True)(y))
    steps = np.asarray(total(y)[1])
    assert len(set(steps.tolist())) > 1  # the lanes finish apart
    assert np.all(np.isfinite(g_rev))
    h = 1e-4 * np.asarray(y0[:, 13])
    dy = jnp.zeros_like(y).at[:, 13].set(h)
    per_lane = lambda y: split_fn(y, on, t_off, cfg)[0][:, 13]  # noqa: E731
    g_fd = np.asarray((per_lane(y + dy) - per_lane(y - dy)) / (2 * h))
    assert np.all(g_fd > 0.1)  # Pa/Pa: the start pressure persists over 5 ms
    np.testing.assert_allclose(g_rev[:, 13], g_fd, rtol=2e-3)  # measured 2.3e-4


def test_the_queue_under_vmap_takes_each_lanes_own_steps(models, intervals, monkeypatch):
    """``queue=``: under vmap the valve and chamber blocks run on work queues (each queue lane
    takes the next block when its own is done). Every block must take exactly the steps it takes
    in the vmapped loops of the default path, so the results agree to rounding: per-lane plants
    (a batched model, as the env runs it), the second interval (valves mid-transient), n_sub = 5,
    two sweeps (one sweep, the env's: tests/envs/test_vector.py); a lane with a plant the solver
    cannot integrate fails alone; called without vmap it is the default path (the same steps;
    traced apart, so equal to rounding)."""
    import equinox as eqx

    from epcjax.solvers import _waveform

    # real queues at this batch (8 lanes: 32 valve blocks on 8 queue lanes, 8 chamber blocks on 2),
    # not what the 16-lane floor gives a batch this small (16 valve lanes, the vmapped chamber loop)
    monkeypatch.setattr(_waveform, "MIN_QUEUE_LANES", 1)
    m0 = models["m0"]
    y0, on, t_off = (jnp.asarray(a) for a in intervals[1])
    y = _with_meters(y0)
    cfg = _cfg(1e-4)
    V_d = m0.params.chamber.V_d * (1.0 + 0.1 * jnp.linspace(-1, 1, LANES))
    V_d = V_d.at[5].set(jnp.nan)  # lane 5: a plant the solver cannot integrate

    def run(queue):  # two sweeps: the valve blocks also see p_ch(t) from the chamber (one: the vector env's test)
        def one(V, y, on, t_off):
            m = eqx.tree_at(lambda m: m.params.chamber.V_d, m0, V)
            return split_interval(m, on, t_off, y, TS, config=cfg, n_sub=N_SUB, meters=True, sweeps=2, queue=queue)

        return jax.jit(jax.vmap(one))(V_d, y, on, t_off)

    (y1_q, f_q), (y1_p, f_p) = run(1.0), run(None)
    for key in ("valve_steps", "chamber_steps", "num_steps", "result_code"):
        np.testing.assert_array_equal(np.asarray(f_q[key]), np.asarray(f_p[key]), err_msg=key)
    codes = np.asarray(f_q["result_code"])
    assert codes[5] != 0 and np.all(np.delete(codes, 5) == 0)  # the failure stays in its lane
    ok = np.arange(LANES) != 5
    scale = np.concatenate([np.asarray(epcjax.M0.state_scale), np.full(4, 1e-4)])
    assert np.max(np.abs(np.asarray(y1_q - y1_p))[ok] / scale) < 1e-8  # rounding (measured 1e-9)
    assert np.max(np.abs(np.asarray(f_q["y"] - f_p["y"]))[ok] / scale) < 1e-8
    assert len(set(np.asarray(f_p["valve_steps"])[ok].ravel().tolist())) > 3  # the blocks take different steps
    alone = [split_interval(m0, on[0], t_off[0], y[0], TS, config=cfg, meters=True, queue=q) for q in (1.0, None)]
    np.testing.assert_array_equal(np.asarray(alone[0][1]["valve_steps"]), np.asarray(alone[1][1]["valve_steps"]))
    np.testing.assert_allclose(np.asarray(alone[0][0]), np.asarray(alone[1][0]), rtol=1e-10, atol=0)  # measured 3e-11


@pytest.mark.parametrize("queue", [0, -1.0, True, float("nan"), float("inf"), "1"])
def test_the_queue_refuses_a_bad_lane_count(models, intervals, queue):
    y0, on, t_off = intervals[0]
    with pytest.raises(ValueError, match="queue must be None or a number of lanes"):
        split_interval(models["m0"], on[0], t_off[0], y0[0], TS, config=_cfg(1e-4), queue=queue)


def test_a_queue_has_at_least_16_lanes_and_the_chamber_queue_at_most_64_on_the_cpu():
    from epcjax.solvers._waveform import MAX_CHAMBER_LANES_CPU, _lanes

    assert (_lanes(3.0), _lanes(16.0), _lanes(100.2), _lanes(256)) == (16, 16, 101, 256)
    assert MAX_CHAMBER_LANES_CPU == 64
    if jax.default_backend() == "cpu":
        assert (_lanes(3.0, 64), _lanes(40.5, 64), _lanes(256, 64), _lanes(100, 8)) == (16, 41, 64, 16)
    else:  # the cap is the CPU's (its cache), not an accelerator's
        assert (_lanes(3.0, 64), _lanes(256, 64)) == (16, 256)

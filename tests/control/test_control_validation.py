"""Cheap input-validation guards of epcjax.control: bad user input gives a ValueError naming the
argument before any design, compile or solve."""

from __future__ import annotations

import numpy as np
import pytest


def _smc_loop(**kw):
    from epcjax.control.benchmark import make_loop

    return make_loop("SMC", **kw)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(t1=0.0), "t1 must be a finite horizon > 0"),
        (dict(t1=-0.1), "t1 must be a finite horizon > 0"),
        (dict(t1=float("nan")), "t1 must be a finite horizon > 0"),
        (dict(t1=0.0123), r"t1 = 0.0123 s must be a positive multiple of Ts = 0.005"),
        (dict(t1=1e-12), "must be a positive multiple of Ts"),
        (dict(t1=0.1, max_chunk=0), "max_chunk must be an integer >= 1, got 0"),
        (dict(t1=0.1, max_chunk=-5), "max_chunk must be an integer >= 1"),
        (dict(t1=0.1, max_chunk=2.5), "max_chunk must be an integer >= 1"),
    ],
)
@pytest.mark.parametrize("entry", ["simulate", "batch_simulate"])
def test_simulate_rejects_bad_horizon_and_chunk(entry, kw, match, short_step):
    import jax.numpy as jnp

    from epcjax.control.loop import batch_simulate, simulate

    with pytest.raises(ValueError, match=match):
        if entry == "simulate":
            simulate(_smc_loop(), short_step, progress=False, **kw)
        else:
            batch_simulate(lambda th: _smc_loop(), jnp.zeros((2, 1)), short_step, progress=False, **kw)


def test_loop_rejects_observer_designed_for_another_ts(m2):
    from epcjax.control.loop import ClosedLoop, DirectMassFlow
    from epcjax.control.observer import HighGainObserver
    from epcjax.control.smc import SlidingMode

    obs = HighGainObserver.design(Ts=5e-3)
    with pytest.raises(ValueError, match=r"designed for Ts = 0.005 s.*ClosedLoop.Ts = 0.001 s"):
        ClosedLoop(plant=m2, controller=SlidingMode(), allocator=DirectMassFlow(), estimator=obs, Ts=1e-3)
    ok = ClosedLoop(plant=m2, controller=SlidingMode(), allocator=DirectMassFlow(), estimator=obs, Ts=5e-3)
    assert ok.estimator is obs
    # an observer designed at 1 ms fits a 1 ms loop (as SMC2's sample time)
    ClosedLoop(plant=m2, controller=SlidingMode(), allocator=DirectMassFlow(),
               estimator=HighGainObserver.design(Ts=1e-3), Ts=1e-3)  # fmt: skip


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda h: h.HInfController.design(Ts=0.0), "Ts must be finite and > 0"),
        (lambda h: h.HInfController.design(Ts=-5e-3), "Ts must be finite and > 0"),
        (lambda h: h.HInfController.design(Ts=None), "Ts must be a number > 0"),
        (lambda h: h.HInfController.design(order=0), "order must be an integer >= 1, got 0"),
        (lambda h: h.HInfController.design(order=2.5), "order must be an integer >= 1"),
        (lambda h: h.synthesize(order=0), "order must be an integer >= 1"),
        (lambda h: h.synthesize(order=5, Ts=0.0), "Ts must be finite and > 0"),
        (lambda h: h.d2c_bilinear(None, 0.0), "Ts must be finite and > 0"),
    ],
)
def test_hinf_rejects_bad_ts_and_order(call, match):
    from epcjax.control import hinf

    with pytest.raises(ValueError, match=match):
        call(hinf)


@pytest.mark.parametrize(
    "t, xr, match",
    [
        ([1.0, 1.0], [1e-3, 1e-3], "duration T = t\\[-1\\] - t\\[0\\] must be > 0"),
        ([1.0, 0.5], [1e-3, 1e-3], "must be > 0"),
        ([0.0], [1e-3], "at least 2 samples"),
        ([0.0, 1.0, 0.5, 2.0], [1e-3] * 4, "non-decreasing time grid t, got t\\[1\\] = 1.0 > t\\[2\\] = 0.5"),
    ],
)
@pytest.mark.parametrize("name", ["eps2", "eps2_printed", "eps2_rms"])
def test_eps2_rejects_degenerate_input(t, xr, match, name):
    from epcjax.control import indices

    with pytest.raises(ValueError, match=match):
        getattr(indices, name)(np.asarray(t), np.asarray(xr), np.zeros(len(t)))


@pytest.mark.parametrize("name", ["eps2_printed", "eps2_rms"])
def test_mean_reference_forms_reject_a_zero_mean_reference(name):
    """The printed and RMS forms divide by mean(x_ref); eps2 (by X100) does not."""
    from epcjax.control import indices

    t, xr = np.array([0.0, 0.5, 1.0]), np.zeros(3)
    with pytest.raises(ValueError, match=f"{name} normalises by mean\\(x_ref\\), which must be finite and nonzero"):
        getattr(indices, name)(t, xr, np.full(3, 1e-3))
    assert indices.eps2(t, xr, np.full(3, 1e-3)) == pytest.approx(10.0)


@pytest.mark.parametrize("x100", [0.0, -1e-2, float("nan"), float("inf")])
def test_eps2_rejects_bad_x100(x100):
    from epcjax.control.indices import eps2

    with pytest.raises(ValueError, match=f"x100, which must be a finite stroke > 0 m, got {x100!r}"):
        eps2(np.array([0.0, 1.0]), np.full(2, 1e-3), np.zeros(2), x100=x100)


def test_eps2_rejects_signals_off_the_grid():
    from epcjax.control import indices

    t = np.linspace(0.0, 1.0, 11)
    with pytest.raises(ValueError, match=r"on the time grid t \(shape \(11,\)\), got shapes \(11,\) and \(10,\)"):
        indices.eps2(t, np.full(11, 2e-3), np.zeros(10))
    with pytest.raises(ValueError, match="1-D time grid t"):
        indices.eps2_rms(t.reshape(1, -1), np.full((1, 11), 2e-3), np.zeros((1, 11)))
    with pytest.raises(ValueError, match="test must be 'step' or 'engagement', got 'ramp'"):
        indices.eps2_columns("ramp", t, np.full(11, 2e-3), np.zeros(11))


def test_eps2_still_computes():
    from epcjax.control.indices import eps2, eps2_printed, eps2_rms

    t = np.linspace(0.0, 1.0, 11)
    assert eps2(t, np.full(11, 2e-3), np.full(11, 2e-3)) == 0.0
    assert eps2(t, np.full(11, 2e-3), np.full(11, 1e-3)) == pytest.approx(10.0)  # 1 mm of X100 = 10 mm
    assert eps2_rms(t, np.full(11, 2e-3), np.full(11, 1e-3)) == pytest.approx(50.0)  # 1 mm of mean 2 mm
    assert eps2_printed(t, np.full(11, 2e-3), np.full(11, 1e-3)) == pytest.approx(25.0)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(n_periods=3, n_skip=3), r"n_skip must be an integer in \[0, n_periods - 1\] = \[0, 2\], got 3"),
        (dict(n_periods=3, n_skip=5), "n_skip must be an integer in"),
        (dict(n_periods=3, n_skip=-1), "n_skip must be an integer in"),
        (dict(n_periods=0, n_skip=0), "n_periods must be an integer >= 1, got 0"),
    ],
)
def test_mean_flow_on_m0_rejects_empty_window(kw, match):
    from epcjax.control.massflow import mean_flow_on_m0

    with pytest.raises(ValueError, match=match):
        mean_flow_on_m0(1e-3, 2e5, 24.0, **kw)

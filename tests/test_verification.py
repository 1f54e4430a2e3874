"""The six verification runs of Figs. 2.7-2.10 on M0, smooth and hard: what MODEL.md 6 says they show.

Also: the default smoothing stays within 1 % (L2 index (3.3)) of the exact hard-mode solution on
every scenario of MODEL.md, and the smooth model converges to the hard one as the widths shrink.
"""

import numpy as np
import pytest

import epcjax
from epcjax.analysis.deviation import l2_deviation
from epcjax.scenarios import VERIFICATION

MODES = ("m0", "m0_hard")
T_ON = 0.05


def _valves(scenario):
    return {"small": ("sl",), "big": ("bl",), "both": ("sl", "bl")}[scenario.split("-")[1]] if scenario.startswith(
        "disengage") else {"small": ("se",), "big": ("be",), "both": ("se", "be")}[scenario.split("-")[1]]


def _t_off(scenario):
    return 0.25 if scenario.startswith("disengage") else 0.85


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("scenario", VERIFICATION)
def test_valve_transients(run, outputs, scenario, mode):
    tr, out = run(mode, scenario), outputs(mode, scenario)
    t = np.asarray(tr.t)
    x_lim2 = {"sl": 0.8e-3, "se": 0.8e-3, "bl": 1.0e-3, "be": 1.0e-3}
    for j in _valves(scenario):
        i, x = np.asarray(tr.state(f"i_{j}")), np.asarray(tr.state(f"x_{j}"))
        u = np.asarray(out[f"u_term_{j}"])
        # fully open (at the stop) between 2 and 8 ms after switch-on
        opened = (t >= T_ON) & (x >= x_lim2[j])
        assert np.any(opened), j  # the event happens before its time is read (argmax of all-False is 0)
        t_open = t[np.argmax(opened)] - T_ON
        assert 2e-3 <= t_open <= 8e-3, (j, t_open)
        # current dip while the armature moves: the current falls somewhere before the valve is open
        window = (t >= T_ON) & (t <= T_ON + t_open)
        assert np.any(np.diff(i[window]) < -1e-3), j
        # the current settles at U_sup / (R + r_DS)
        R = 11.3 if j in ("sl", "se") else 9.1
        k_on = np.searchsorted(t, _t_off(scenario) - 0.005)
        assert i[k_on] == pytest.approx(24.0 / (R + 0.071), rel=5e-3)
        # switch-off: avalanche at U_sup - U_BR = -47 V while the current flows, then 0 V
        t_off = _t_off(scenario)
        after = t > t_off
        flowing = after & (i > 1e-2)
        assert np.any(flowing) and np.allclose(u[flowing], -47.0, atol=0.5), j
        released_at = after & (i <= 1e-6)
        assert np.any(released_at), j
        t_zero = t[np.argmax(released_at)]
        assert t_zero - t_off < 15e-3  # L = N^2/R_sum is 0.12 H (small) to 0.2 H (big) at the stop: 5-10 ms at -47 V
        released = after & (t > t_zero + 1e-4)
        assert np.allclose(u[released], 0.0, atol=1e-2)
        # then the valve closes (back in its seat) within about 20 ms: the closing must happen,
        # after the release (a valve that never closes used to pass: argmax of an all-False mask
        # is 0; caught with the seat moved to x_lim1 = 10 um, where x <= 0 never holds)
        seated = after & (t >= t_zero) & (x <= 0.0)
        assert np.any(seated), (j, "the valve never closes")
        t_closed = t[np.argmax(seated)]
        assert 0.0 <= t_closed - t_zero < 20e-3, (j, t_closed - t_zero)
        assert np.all(i > -1e-3)  # the current never goes (noticeably) negative


@pytest.mark.parametrize("mode", MODES)
def test_disengage_both_ranges(run, outputs, mode):
    tr, out = run(mode, "disengage-both"), outputs(mode, "disengage-both")
    t, p, x = np.asarray(tr.t), np.asarray(tr.state("p_ch")), np.asarray(tr.state("x_pst"))
    assert 4.0e5 <= p.max() <= 4.5e5
    assert 14e-3 <= x[-1] <= 16e-3
    filling = (t > 0.06) & (t < 0.25)
    # non-monotonic pressure while filling (piston inertia, degressive Fl): a dip of physical size
    # below the running maximum, not a numerical wiggle. The model gives 4.2 kPa (smooth and hard;
    # the thesis' Fig. 2.8 shows a larger one, its Fl is only plotted); 2 kPa is 20x the largest
    # step-to-step noise seen at rtol 1e-6. Caught: k_pst x 2 (dip 1.0 kPa, the ranges above still
    # met; the old check np.any(np.diff(p) < 0) passed it), k_pst x 3 (no dip at all).
    pf = p[filling]
    dip = np.max(np.maximum.accumulate(pf) - pf)
    assert dip > 2e3, dip
    T = np.asarray(out["T_ch"])
    assert T[filling].max() > 300.0  # the gas heats on filling


@pytest.mark.parametrize("mode", MODES)
def test_engagement_cools_and_small_valve_is_slowest(run, outputs, mode):
    t_14 = {}
    for s in ("engage-small", "engage-big", "engage-both"):
        tr = run(mode, s)
        t, x = np.asarray(tr.t), np.asarray(tr.state("x_pst"))
        assert np.any(x < 14e-3), s
        t_14[s] = t[np.argmax(x < 14e-3)]  # first time the stroke falls below 14 mm (from 15.43 mm)
        assert np.asarray(outputs(mode, s)["T_ch"]).min() < 280.0  # the gas cools on exhausting
    assert t_14["engage-small"] > t_14["engage-big"] > t_14["engage-both"]
    for s in ("engage-big", "engage-both"):  # the big valve empties the chamber: the clutch engages
        assert float(run(mode, s).state("x_pst")[-1]) < 2e-3


SCENARIOS_BY_MODEL = {
    "m0": VERIFICATION + ("clutching",),
    "m1": VERIFICATION + ("clutching",),
}


@pytest.mark.parametrize("model,scenario", [(m, s) for m, ss in SCENARIOS_BY_MODEL.items() for s in ss])
def test_default_smoothing_within_one_percent_of_hard(run, model, scenario):
    smooth, hard = run(model, scenario), run(f"{model}_hard", scenario)
    assert smooth.ok and hard.ok
    for name in ("p_ch", "x_pst"):
        eps = float(l2_deviation(hard.t, hard.state(name), smooth.state(name)))
        assert eps < 1.0, (model, scenario, name, eps)


CONVERGENCE = ("disengage-small", "engage-small")


@pytest.mark.parametrize("scenario", CONVERGENCE)
def test_smooth_converges_to_hard_at_first_order_as_widths_shrink(run, scenario):
    """The L2 deviation (3.3) from the exact hard-mode solution halves with each halving of the
    widths (scales 4, 2, 1 x the defaults), for p_ch and for x_pst: a first-order rate.

    Measured (bench/smoothing.py and this test): factors 1.86-2.01 per halving on both scenarios
    and both states; the bound 1.7 per halving rejects a zeroth-order error (a width that does not
    scale, or a smooth switch centred off the hard one's threshold: the error plateaus).
    Caught: `Smoothing.scaled` not scaling the friction width ``v_pst`` (factors 0.99-1.03 on
    disengage-small). Not caught, as expected: any other single width left unscaled (md, i, Pi,
    x_v, x_pst: factors unchanged, the friction band dominates the deviation on these runs).
    """
    from tests.conftest import N_SAVE

    hard = run("m0_hard", scenario)
    errs = []
    for scale in (4.0, 2.0, 1.0):
        tr = run("m0", scenario) if scale == 1.0 else epcjax.simulate(
            epcjax.make_model("m0", smoothing=scale), scenario, n_save=N_SAVE)
        errs.append([float(l2_deviation(hard.t, hard.state(n), tr.state(n))) for n in ("p_ch", "x_pst")])
    e = np.asarray(errs)  # (scale, state)
    rate = e[:-1] / e[1:]
    assert np.all(rate > 1.7), (scenario, e, rate)

"""The model-deviation index (3.3) on analytic signals, and the M1/M2-vs-M0 deviations of the
clutching scenario (Section 3: what the simplifications cost) bounded."""

import numpy as np
import pytest

from epcjax.analysis.deviation import l2_deviation, total_deviation


def test_l2_deviation_closed_forms():
    """(3.3) = 100 sqrt(1/T int ((y_ref - y)/mean(y_ref))^2 dt) on signals with closed forms:

    * y_ref = 2, y = 2 + a sin(2 pi 3 (t - t0)/T): eps = 100 a / (2 sqrt 2);
    * y_ref = t on [1, 3] (mean 2), y = 0: eps = 100 sqrt(1/2 int_1^3 t^2/4 dt) = 100 sqrt(13/12),
      on a geometric (non-uniform) grid, so the integral means must be time integrals;
    * columns (n_t, 2) are independent; the total (2.78) is the root sum of squares.

    Caught: the mean of y_ref taken over samples instead of time (4 % off on the geometric grid),
    T taken as t[-1] instead of t[-1] - t[0] (factor sqrt(3/2)), the square root dropped.
    """
    t = np.linspace(0.5, 2.5, 40001)
    a = 0.3
    y = 2.0 + a * np.sin(2 * np.pi * 3 * (t - 0.5) / 2.0)
    assert float(l2_deviation(t, np.full_like(t, 2.0), y)) == pytest.approx(100 * a / (2 * np.sqrt(2)), rel=1e-7)
    tg = 1.0 + 2.0 * (np.geomspace(1.0, 101.0, 20001) - 1.0) / 100.0  # 1..3, dense near 1
    assert float(l2_deviation(tg, tg, np.zeros_like(tg))) == pytest.approx(100 * np.sqrt(13 / 12), rel=1e-6)
    both = np.asarray(l2_deviation(tg, np.stack([tg, tg], 1), np.stack([np.zeros_like(tg), 0.5 * tg], 1)))
    np.testing.assert_allclose(both, [100 * np.sqrt(13 / 12), 50 * np.sqrt(13 / 12)], rtol=1e-6)  # y_ref - y = t/2: half
    assert float(total_deviation(3.0, 4.0)) == pytest.approx(5.0, rel=1e-15)


# Measured on the session's grid (N_SAVE, default smoothing, rtol 1e-6): M1 10.37 % (p_ch) and
# 12.58 % (x_pst), M2 11.76 % and 22.27 %. The bounds leave 15-20 % over them.
BOUNDS = {"m1": {"p_ch": 12.0, "x_pst": 15.0}, "m2": {"p_ch": 13.5, "x_pst": 25.0}}


def test_m1_and_m2_deviation_from_m0_on_clutching_is_bounded(run):
    """The L2 deviation (3.3) of M1 and M2 from M0 on `clutching` (M0 the reference, as in
    Section 3.1-3.2), computed twice: by `l2_deviation` and by bench/peers.py's `l2_percent`
    (written without project imports). Both models stay within the bounds above; M2, which
    neglects friction, tracks the stroke worse than M1 (the thesis' finding, Fig. 3.7: 3.4 ->
    14.5 %); every deviation is > 1 % (the models really differ from M0).

    Caught (the wrong model's parameter changed, M0 not): M1 without friction (x_pst 22.3 %),
    M1 or M2 with alpha 0.5 (33.7 %, 45.5 %) or V_d x 1.2 (25.0 %, 40.5 %).
    """
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import peers  # noqa: E402

    ref = run("m0", "clutching")
    t = np.asarray(ref.t)
    eps = {}
    for name in ("m1", "m2"):
        tr = run(name, "clutching")
        np.testing.assert_array_equal(np.asarray(tr.t), t)
        for s in ("p_ch", "x_pst"):
            e = float(l2_deviation(t, ref.state(s), tr.state(s)))
            e_np = float(peers.l2_percent(t, np.asarray(tr.state(s)), np.asarray(ref.state(s))))
            assert e == pytest.approx(e_np, rel=1e-10), (name, s)
            assert 1.0 < e < BOUNDS[name][s], (name, s, e)
            eps[name, s] = e
    assert eps["m2", "x_pst"] > eps["m1", "x_pst"]

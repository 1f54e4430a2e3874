"""Equilibria of M2, (4.25) vs eigenvalues vs Appendix B, and the fold/cusp structure (Section 6.3)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from epcjax.analysis import stability as stab

X_STAR = 6.071e-3  # (B.2)
P_STAR = 2.8987e5
RESIDUAL_TOL = 1e-9  # 1/s in units of each state's scale; the roots are converged to ~1e-12


def test_nominal_equilibrium_is_found_and_stable(m2):
    """At the nominal V_d, the trajectory with the gas mass of x* has exactly one equilibrium: x*."""
    m_star = float(stab.gas_mass_on_curve(m2, X_STAR))
    e = stab.equilibria_at_mass(m2, m_star)
    assert e["x"].size == 1
    assert e["x"][0] == pytest.approx(X_STAR, abs=1e-9)
    assert e["p"][0] == pytest.approx(P_STAR, rel=2e-5)  # (B.2) is printed with 5 digits
    assert e["cls"][0] == stab.STABLE and e["cls_eig"][0] == stab.STABLE
    assert np.all(e["residual"] < RESIDUAL_TOL)
    assert abs(e["mass_error"][0]) < 1e-10
    # Appendix B quotes dFl2/dx(x*) = 2.4e4 N/m: the cubic of MODEL.md holds it exactly.
    assert float(stab.fl2_slope(m2, X_STAR)) == pytest.approx(2.4e4, rel=1e-6)


@settings(max_examples=12, deadline=None)  # eager autodiff per example: ~1 s each on the shared CPU
@given(st.floats(0.0, 0.02), st.floats(1e-4, 4e-3))
def test_jacobian_is_appendix_b_and_classes_agree(m2, x, V_d):
    """The autodiff Jacobian at an equilibrium equals (B.3), g equals (B.4), its eigenvalues give
    a1, a2 of (4.19)-(4.20), and the class by (4.25) equals the class by the eigenvalues."""
    m = stab.with_dead_volume(m2, V_d)
    c = stab.classify(m, [x])
    p = float(c["p"][0])
    pr = m.params
    A, k, mp = float(pr.piston.A_pst), float(pr.piston.k_pst), float(pr.piston.m_pst)
    V = V_d + A * x
    dfl = float(stab.fl2_slope(m, x))
    J = np.asarray(stab.jacobian(m, np.asarray([p, 0.0, x])))
    J_b3 = np.asarray([[0.0, -p * A / V, 0.0], [A / mp, -k / mp, -dfl / mp], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(J, J_b3, rtol=1e-12, atol=1e-12 * np.abs(J_b3).max())
    g = np.asarray(m.g(np.asarray([p, 0.0, x])))
    np.testing.assert_allclose(g, [float(pr.constants.R * pr.disturbances.T_amb) / V, 0.0, 0.0], rtol=1e-13)
    ev = c["eigvals"][0]
    assert np.min(np.abs(ev)) < 1e-9 * np.max(np.abs(ev))  # the structural zero pole, (4.21)
    a1 = -np.sum(ev).real
    assert a1 == pytest.approx(k / mp, rel=1e-9)
    a2 = float(c["criterion"][0]) / mp
    assert float(c["a2_eig"][0]) == pytest.approx(a2, rel=1e-7, abs=1e-9 * k / mp * 1e3)
    assert c["cls"][0] == c["cls_eig"][0]


def test_three_equilibria_exactly_where_425_fails(m2):
    """V_d = 3e-3 m^3: (4.25) fails on a band of strokes; a trajectory whose gas mass lies in the
    fold window has three equilibria (stable, unstable, stable), outside it one."""
    m = stab.with_dead_volume(m2, 3e-3)
    folds = stab.fold_points(m)
    assert folds.size == 2 and 5e-3 < folds[0] < folds[1] < 10e-3
    m_lo, m_hi = sorted(float(stab.gas_mass_on_curve(m, f)) for f in folds)
    inside = stab.equilibria_at_mass(m, 0.5 * (m_lo + m_hi))
    assert inside["x"].size == 3
    assert list(inside["cls"]) == [stab.STABLE, stab.UNSTABLE, stab.STABLE]
    assert list(inside["cls_eig"]) == list(inside["cls"])
    assert folds[0] < inside["x"][1] < folds[1]  # the unstable one lies where (4.25) < 0
    assert np.all(inside["residual"] < RESIDUAL_TOL) and np.all(np.abs(inside["mass_error"]) < 1e-10)
    for mg in (m_lo * 0.999, m_hi * 1.001):
        e = stab.equilibria_at_mass(m, mg)
        assert e["x"].size == 1 and e["cls"][0] == stab.STABLE


def test_nominal_dead_volume_has_no_fold_and_the_cusp_separates(m2):
    assert stab.fold_points(m2).size == 0  # (4.25) holds on all of 0..20 mm at the nominal V_d
    cp = stab.cusp(m2)
    assert cp["result_code"] == 0 and 1e-3 < cp["V_d_c"] < 3e-3
    xs = np.linspace(0.0, 0.02, 4001)  # the grid length of fold_points: one executable
    below = np.asarray(stab._on_grid(stab.Criterion(stab.with_dead_volume(m2, cp["V_d_c"] * 0.999)), xs))
    above = np.asarray(stab._on_grid(stab.Criterion(stab.with_dead_volume(m2, cp["V_d_c"] * 1.001)), xs))
    assert below.min() > 0 > above.min()
    assert xs[np.argmin(above)] == pytest.approx(cp["x_c"], abs=2e-4)


def test_equilibrium_map_residuals_and_threshold(m2):
    V_d = np.asarray([5.5982e-4, 1.5e-3, 2.5e-3, 4e-3])
    x = np.linspace(0.0, 0.02, 16)
    emap = stab.equilibrium_map(m2, V_d, x)
    assert emap.p.shape == (4, 16)
    assert np.all(emap.root_code == 0) and np.all(emap.residual < RESIDUAL_TOL)
    np.testing.assert_array_equal(emap.cls, emap.cls_eig)
    assert np.all(emap.cls[:2] == stab.STABLE)  # below the cusp volume: all stable
    assert np.any(emap.cls[2:] == stab.UNSTABLE)
    # p*(x) does not depend on V_d (force balance), only the stability does.
    np.testing.assert_allclose(emap.p, np.broadcast_to(emap.p[0], emap.p.shape), rtol=1e-13)

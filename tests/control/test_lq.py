"""LQ servo: the gains solve the CARE (5.5), the servo's closed loop (5.6) is Hurwitz."""

from __future__ import annotations

import numpy as np
import pytest

from epcjax.control.base import X_STAR
from epcjax.control.lq import LQ_Q_DEFAULT, LQServo, augmented, care_gain, care_residual, linearise


def test_linearisation_is_appendix_b(m2):
    """(B.3)-(B.4) at x*, and the characteristic polynomial (4.18)-(4.21): a3 = 0."""
    A, B = linearise(m2)
    p = m2.params
    A_pst, m_pst, k_pst = float(p.piston.A_pst), float(p.piston.m_pst), float(p.piston.k_pst)
    V = float(p.chamber.V_d) + A_pst * X_STAR[2]
    assert A[0, 1] == pytest.approx(-X_STAR[0] * A_pst / V, rel=1e-12)
    assert A[1, 0] == pytest.approx(A_pst / m_pst, rel=1e-12)
    assert A[1, 1] == pytest.approx(-k_pst / m_pst, rel=1e-12)
    assert A[1, 2] == pytest.approx(-2.4e4 / m_pst, rel=1e-6)  # dFl2/dx(x*) = 2.4e4 N/m
    assert B[0, 0] == pytest.approx(float(p.constants.R * p.disturbances.T_amb) / V, rel=1e-12)
    poly = np.poly(A)
    assert abs(poly[3]) < 1e-9 * abs(poly[2])


@pytest.mark.parametrize("Q", [LQ_Q_DEFAULT, (1e-13, 1e-2, 1e3, 1e5), (0.0, 0.0, 1e2, 1e4)])
def test_care_residual_and_hurwitz(m2, Q):
    A, B = linearise(m2)
    Ab, B1, _ = augmented(A, B)
    Qm, R = np.diag(Q), np.array([[1.0]])
    K, P = care_gain(Ab, B1, Qm, R)
    assert care_residual(Ab, B1, Qm, R, P) < 1e-8
    assert np.all(np.linalg.eigvalsh(0.5 * (P + P.T)) > -1e-12 * np.max(np.abs(P)))  # P >= 0
    ctrl = LQServo.design(m2, Q=Q)
    assert np.allclose(np.asarray(ctrl.K), K[0])
    eig = np.linalg.eigvals(ctrl.closed_loop_matrix())
    assert np.all(eig.real < 0), eig


def test_sampled_lq_is_stable_at_5ms(m2):
    """The 5 ms zero-order-hold implementation of the continuous gains (forward-Euler integral)
    keeps the linearised loop Schur stable."""
    from scipy.linalg import expm

    ctrl = LQServo.design(m2)
    A, B = linearise(m2)
    Ts = 5e-3
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3] = A, B[:, 0]
    E = expm(M * Ts)
    Ad, Bd = E[:3, :3], E[:3, 3]
    K = np.asarray(ctrl.K)
    # states [dx (3), z]: u = -K[:3] dx - K[3] z; z+ = z - Ts x_pst
    Acl = np.zeros((4, 4))
    Acl[:3, :3] = Ad - np.outer(Bd, K[:3])
    Acl[:3, 3] = -Bd * K[3]
    Acl[3, :3] = [0.0, 0.0, -Ts]
    Acl[3, 3] = 1.0
    assert np.max(np.abs(np.linalg.eigvals(Acl))) < 1.0


def test_bad_q_names_the_value(m2):
    with pytest.raises(ValueError, match="non-negative"):
        LQServo.design(m2, Q=(1.0, -1.0, 1.0, 1.0))

"""H-inf with exact linearisation (5.7)-(5.8): synthesis, the w-plane map, the sampled loop."""

from __future__ import annotations

import numpy as np
import pytest

from epcjax.control.hinf import HInfController, d2c_bilinear, sampled_radius, synthesize

STROKES = np.array([0.25, 1.0, 3.0, 5.0, 7.0, 10.0]) * 1e-3  # m


@pytest.fixture(scope="module")
def hinf():
    return HInfController.design(Ts=5e-3)


def test_bilinear_map_preserves_the_frequency_response():
    """G_w(w) = G_d(z) at w = (2/Ts)(z-1)/(z+1), evaluated independently on the unit circle."""
    import control as ct

    rng = np.random.default_rng(0)
    Ts = 5e-3
    A = 0.9 * np.diag(rng.uniform(-1, 1, 4)) + 0.05 * rng.standard_normal((4, 4))
    sys_d = ct.ss(A, rng.standard_normal((4, 2)), rng.standard_normal((3, 4)), rng.standard_normal((3, 2)), Ts)
    sys_w = d2c_bilinear(sys_d, Ts)
    for th in (0.1, 0.7, 2.0):
        z = np.exp(1j * th)
        w = (2 / Ts) * (z - 1) / (z + 1)
        Gd = np.asarray(sys_d.C) @ np.linalg.solve(z * np.eye(4) - np.asarray(sys_d.A), np.asarray(sys_d.B)) + sys_d.D
        Gw = np.asarray(sys_w.C) @ np.linalg.solve(w * np.eye(4) - np.asarray(sys_w.A), np.asarray(sys_w.B)) + sys_w.D
        assert np.allclose(Gd, Gw, rtol=1e-9, atol=1e-9)


def _closed_loop_A(P, K, n_meas=2, n_con=1):
    """The closed loop's A matrix, interconnected by hand (not python-control's lft): the last
    ``n_con`` inputs of P are K's outputs u, the last ``n_meas`` outputs of P are K's inputs y,
    u = Ck xk + Dk y, y = C2 x + D22 u."""
    A, B, C, D = (np.asarray(M, float) for M in (P.A, P.B, P.C, P.D))
    Ak, Bk, Ck, Dk = (np.asarray(M, float) for M in (K.A, K.B, K.C, K.D))
    B2, C2, D22 = B[:, -n_con:], C[-n_meas:, :], D[-n_meas:, -n_con:]
    Q = np.linalg.inv(np.eye(n_con) - Dk @ D22)  # u = Q (Ck xk + Dk C2 x)
    u_x, u_xk = Q @ Dk @ C2, Q @ Ck
    y_x, y_xk = C2 + D22 @ u_x, D22 @ u_xk
    return np.block([[A + B2 @ u_x, B2 @ u_xk], [Bk @ y_x, Ak + Bk @ y_xk]])


def test_synthesis_stabilises_the_generalised_plant():
    """The closed loop of the w-plane generalised plant with the reduced and with the
    residualised full controller has all eigenvalues in the open left half plane (computed here from a hand-built
    interconnection, not the synthesis' own "stable" flag). Caught: the controller's sign
    flipped (positive feedback: eigenvalues in the right half plane)."""
    from epcjax.control.hinf import residualize_fast

    syn = synthesize(order=5, Ts=5e-3)
    assert np.isfinite(syn["gamma"]) and syn["gamma"] > 0
    # the reduced controller and the residualised one the synthesis' norms use (the raw hinfsyn
    # controller, with its mode near -1.2e13 rad/s, is too ill-conditioned for this: its
    # hand-built loop shows an eigenvalue at +82 rad/s; largest real part today: -1.0 for both)
    for K in (syn["K"], residualize_fast(syn["K_full"])):
        eig = np.linalg.eigvals(_closed_loop_A(syn["P"], K))
        assert eig.size == syn["P"].nstates + K.nstates
        assert np.max(eig.real) < 0, np.max(eig.real)
    assert syn["norms_slow"]["stable"] and syn["norms_reduced"]["stable"]
    assert syn["K"].nstates == 5
    # the reduced controller's closed-loop norm stays within 10 % of the full one's
    assert syn["norms_reduced"]["all"] <= 1.1 * syn["norms_slow"]["all"]


def test_sampled_loop_is_stable_at_every_stroke(hinf):
    """The 5 ms loop (ZOH, linearised M2 at rest states over the stroke) is Schur stable with the
    sampled design and beta = 0.8; with the full cancellation of the exact linearisation (beta =
    1) it is not at low stroke (why beta < 1, docs/control.md)."""
    import equinox as eqx

    assert np.all(sampled_radius(hinf, STROKES) < 0.99)
    exact = eqx.tree_at(lambda c: c.beta, hinf, 1.0)
    assert sampled_radius(exact, [1e-3])[0] > 1.0


def test_rest_initialisation_holds_the_piston(hinf, m2):
    """At a rest state with x_ref = x_pst, the initialised controller demands (almost) no flow."""
    import jax.numpy as jnp

    from epcjax.control.base import Estimate, Measurement, RefSample
    from epcjax.control.loop import rest_state

    y = rest_state(m2, 6e-3)
    est = Estimate(x=y[2], v=y[1], a=jnp.zeros(()), p_ch=y[0])
    ref = RefSample(r=y[2], r1=jnp.zeros(()), r2=jnp.zeros(()), r3=jnp.zeros(()))
    d = m2.params.disturbances
    meas = Measurement(t=jnp.zeros(()), x_pst=y[2], p_ch=y[0], U_sup=d.U_sup, p_sup=d.p_sup)
    cmd, _ = hinf(hinf.init(est, ref), est, ref, meas, 5e-3)
    assert abs(float(cmd.sigma)) < 1e-3 * float(cmd.sigma_max)

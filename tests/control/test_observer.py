"""High-gain observer (5.23)-(5.29): eigenvalues, exactness on ramps, convergence on M2."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from epcjax.control.base import Estimate, Measurement
from epcjax.control.observer import HGO_ALPHA, HGO_EPS, HighGainObserver, transfer_matrix


def _meas(y):
    z = jnp.zeros(())
    return Measurement(t=z, x_pst=jnp.asarray(y, float), p_ch=z + 1e5, U_sup=z + 24, p_sup=z + 9.5e5)


def _run(obs, ys):
    dummy = Estimate(x=0.0, v=0.0, a=0.0, p_ch=0.0)

    def body(st, y):
        est, st = obs(st, _meas(y), dummy, obs.Ts)
        return st, jnp.stack([est.x, est.v, est.a])

    st0 = obs.init(_meas(ys[0]), obs.Ts)
    return np.asarray(jax.lax.scan(body, st0, jnp.asarray(ys))[1])


def test_eigenvalues_are_roots_over_eps():
    F, _ = transfer_matrix()
    ev = np.sort_complex(np.linalg.eigvals(F))
    ref = np.sort_complex(np.roots([1.0, *HGO_ALPHA]) / HGO_EPS)
    assert np.allclose(ev, ref, rtol=1e-9)
    obs = HighGainObserver.design(Ts=5e-3)
    assert np.max(np.abs(np.linalg.eigvals(np.asarray(obs.Phi)))) < 1.0  # Schur at 5 ms


def test_exact_on_a_ramp():
    """For y = c t the estimate converges to [c t, c, 0] (the first-order hold is exact)."""
    obs = HighGainObserver.design(Ts=5e-3)
    t = np.arange(200) * 5e-3
    c = 0.02
    est = _run(obs, c * t)
    assert np.allclose(est[-50:, 1], c, rtol=1e-6)
    assert np.allclose(est[-50:, 2], 0.0, atol=1e-6)


def test_converges_to_true_velocity_on_m2(smc_step_m2):
    """Fed the noise-free samples of x_pst of an M2 closed loop (6 mm step at 0.05 s), the
    velocity estimate follows the true velocity: within 5 % of the peak velocity while the
    piston runs up (0.1-0.15 s), and converged (error below 0.1 % of the peak) once the motion
    has settled (t > 0.3 s). (While the piston brakes hard, the jerk is large and the error of
    the O(eps) observer transiently reaches about 15 % of the peak.)"""
    r = smc_step_m2["simple"]
    iv = r.intervals
    obs = HighGainObserver.design(Ts=5e-3)
    est = _run(obs, iv["x_meas"])
    v_true, t = iv["true"][:, 1], iv["t"]
    v_peak = np.max(np.abs(v_true))
    run_up = (t >= 0.1) & (t < 0.15)
    assert np.max(np.abs(est[run_up, 1] - v_true[run_up])) < 0.05 * v_peak
    late = t > 0.3
    assert np.max(np.abs(est[late, 1] - v_true[late])) < 1e-3 * v_peak
    assert np.max(np.abs(est[late, 0] - iv["true"][late, 0])) < 1e-6  # position: 1 um


def test_estimates_are_saturated():
    obs = HighGainObserver.design(Ts=5e-3)
    est = _run(obs, np.concatenate([np.zeros(5), np.full(20, 0.02)]))  # a 20 mm jump: peaking
    assert np.all(np.abs(est[:, 1]) <= 0.5 + 1e-12) and np.all(np.abs(est[:, 2]) <= 200 + 1e-9)


def test_bad_eps_names_the_value():
    with pytest.raises(ValueError, match="eps must be > 0"):
        HighGainObserver.design(eps=0.0)

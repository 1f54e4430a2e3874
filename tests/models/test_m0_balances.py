"""M0: equilibrium of the exhausted state, mass and energy balances, steady currents."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epcjax
from epcjax.scenarios import M0_EXHAUSTED
from epcjax.solvers import evaluate_outputs
from epcjax.scenarios import N_SWITCH, get_scenario
from tests.conftest import N_SAVE


def test_net_piston_force_vanishes_in_exhausted_state(models):
    m0 = models["m0"]
    a = m0._algebraic(jnp.asarray(M0_EXHAUSTED), jnp.zeros(4))
    applied, F_c = m0.piston_forces(a)
    assert float(applied) == 0.0 and float(F_c) == 0.0  # (2.73): (p - p_amb) A + c_hsp x_hsp0 - Fl(0) = 0
    f = np.asarray(m0.vector_field(0.0, jnp.asarray(M0_EXHAUSTED), jnp.zeros(4)))
    assert f[14] == 0.0 and f[15] == 0.0


def test_mass_balance_integral_of_net_flow(models, run, outputs):
    """int (sigma_sl + sigma_bl - sigma_se - sigma_be) dt equals the change of m_ch (2.63)."""
    for scenario in ("disengage-both", "engage-both"):
        tr, out = run("m0", scenario), outputs("m0", scenario)
        net = np.asarray(out["sigma_sl"] + out["sigma_bl"] - out["sigma_se"] - out["sigma_be"])
        t = np.asarray(tr.t)
        integral = np.trapezoid(net, t)
        dm = float(tr.state("m_ch")[-1] - tr.state("m_ch")[0])
        assert integral == pytest.approx(dm, rel=2e-3), scenario


def test_closed_adiabatic_chamber_energy_balance(models):
    """Valves closed, k_ht = 0: m_ch constant, p V^kappa constant, dU = -p dV (2.5)-(2.8)."""
    m0 = models["m0"]
    p = epcjax.params.replace(m0.params, k_ht=0.0)
    model = epcjax.M0(params=p, smoothing=m0.smoothing)
    V0 = float(p.chamber.V_d + p.piston.A_pst * 5e-3)
    p0 = 3.4e5
    m_ch = p0 * V0 / (287.14 * 293.0)
    y0 = jnp.asarray([0.0] * 12 + [m_ch, p0, 0.0, 5e-3])
    # the schedule padded and the output grid of the session's scenario runs (tests/conftest.py):
    # the solve reuses their compilation (tolerances and parameter values are traced)
    closed = epcjax.DutySchedule.constant([0, 0, 0, 0]).padded(N_SWITCH)
    tr = epcjax.solve(model, closed, y0, 0.2, n_save=N_SAVE, config=epcjax.SolverConfig(rtol=1e-9, atol=1e-9))
    x, pch, m, v = (np.asarray(tr.state(n)) for n in ("x_pst", "p_ch", "m_ch", "v_pst"))
    assert np.ptp(x) > 1e-3  # the piston really moves
    assert np.allclose(m, m_ch, rtol=1e-12)
    V = float(p.chamber.V_d) + float(p.piston.A_pst) * x
    invariant = pch * V**1.4
    assert np.max(np.abs(invariant / invariant[0] - 1)) < 1e-6
    U = pch * V / 0.4
    work = np.concatenate([[0.0], np.cumsum(0.5 * (pch[1:] * v[1:] + pch[:-1] * v[:-1]) * np.diff(np.asarray(tr.t)))])
    assert np.allclose(U - U[0], -float(p.piston.A_pst) * work, atol=1e-4 * abs(U[0]))


def test_steady_currents_reach_u_over_r(run):
    tr = run("m0", "disengage-both")
    k = int(np.searchsorted(np.asarray(tr.t), 0.245))
    i_sl, i_bl = float(tr.state("i_sl")[k]), float(tr.state("i_bl")[k])
    assert i_sl == pytest.approx(24.0 / (11.3 + 0.071), rel=2e-3)  # (2.22) at di/dt = 0, v = 0
    assert i_bl == pytest.approx(24.0 / (9.1 + 0.071), rel=2e-3)


def test_outputs_measured_vector_2_69(models, run):
    m0 = models["m0"]
    tr = run("m0", "disengage-both")
    setup = get_scenario("disengage-both").setup("m0")
    out = evaluate_outputs(m0, setup.inputs, tr)
    y = np.asarray(out["y"])
    assert y.shape == (tr.t.shape[0], 8)
    assert np.array_equal(y[:, 4], np.asarray(tr.state("p_ch"))) and np.array_equal(y[:, 5], np.asarray(tr.state("x_pst")))
    assert np.all(y[:, 6] == 24.0) and np.all(y[:, 7] == 9.5e5)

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
    a = m0.algebraic(jnp.asarray(M0_EXHAUSTED), jnp.zeros(4))
    applied, F_c = m0.piston_forces(a)
    assert float(applied) == 0.0 and float(F_c) == 0.0  # (2.73): (p - p_amb) A + c_hsp x_hsp0 - Fl(0) = 0
    f = np.asarray(m0.vector_field(0.0, jnp.asarray(M0_EXHAUSTED), jnp.zeros(4)))
    assert f[14] == 0.0 and f[15] == 0.0


def test_integrated_net_flow_output_matches_m_ch(models, run, outputs):
    """int (sigma_sl + sigma_bl - sigma_se - sigma_be) dt of the model's own flow outputs equals
    the change of m_ch. dm_ch/dt is coded as that sum (2.63), so this checks the integration
    (and the outputs' consistency with the right-hand side) only; the flow laws themselves are
    checked by the test below."""
    for scenario in ("disengage-both", "engage-both"):
        tr, out = run("m0", scenario), outputs("m0", scenario)
        net = np.asarray(out["sigma_sl"] + out["sigma_bl"] - out["sigma_se"] - out["sigma_be"])
        t = np.asarray(tr.t)
        integral = np.trapezoid(net, t)
        dm = float(tr.state("m_ch")[-1] - tr.state("m_ch")[0])
        assert integral == pytest.approx(dm, rel=2e-3), scenario


# MODEL.md 2-3, written again here (hard switches, exact tables): the valves' flow laws.
KAPPA, R_GAS, ALPHA, P_SUP, T_SUP, P_AMB = 1.4, 287.14, 0.6, 9.5e5, 293.0, 1e5
D_ORIFICE = {"sl": 0.0015, "bl": 0.0035, "se": 0.0015, "be": 0.0035}
PI_CRIT = (2.0 / (KAPPA + 1.0)) ** (KAPPA / (KAPPA - 1.0))


def _psi(Pi):
    """Table 2.3 with Pi clipped to [Pi_crit, 1]."""
    Pi = np.clip(Pi, PI_CRIT, 1.0)
    return np.sqrt(np.maximum(2 * KAPPA / (KAPPA - 1) * (Pi ** (2 / KAPPA) - Pi ** ((KAPPA + 1) / KAPPA)), 0.0))


def _area(x, d):
    """Table 2.4: 0 in the seat, pi d x while opening, pi d^2/4 beyond d/4."""
    return np.where(x < 0.0, 0.0, np.where(x < d / 4.0, np.pi * d * x, np.pi * d * d / 4.0))


def _valve_flows(tr):
    """(load, exhaust) mass flows [kg/s] of (2.67)-(2.68) on the saved states."""
    s = {n: np.asarray(tr.state(n)) for n in tr.state_names}
    V = 5.5982e-4 + 0.0227 * s["x_pst"]  # (2.23)
    p, m = s["p_ch"], s["m_ch"]
    load = sum(ALPHA * _area(s[f"x_{j}"], D_ORIFICE[j]) * P_SUP * _psi(p / P_SUP) / np.sqrt(R_GAS * T_SUP) for j in ("sl", "bl"))
    exh = sum(ALPHA * _area(s[f"x_{j}"], D_ORIFICE[j]) * np.sqrt(p * m / V) * _psi(P_AMB / p) for j in ("se", "be"))
    return load, exh


@pytest.mark.parametrize("scenario", ["disengage-both", "engage-both"])
def test_mass_through_the_valves_by_their_own_flow_laws_is_the_change_of_m_ch(run, scenario):
    """The mass through each valve, from MODEL.md's flow laws written again here and evaluated on
    the saved strokes, pressure and mass (not the model's flow outputs), integrated in time,
    equals m_ch(t) - m_ch(0) at every saved time.

    Measured: 2.2e-5 (disengage-both) and 2.3e-5 (engage-both) of the total change, the hard
    laws on the smooth solution (1 um stroke and 1e-3 Pi bands) plus the trapezoid on the
    0.25-0.5 ms grid; bound 2e-4. Caught: the model's orifice flow 1 % too large (both
    scenarios fail; the test above passes it, its outputs and dm/dt share that flow).
    """
    from scipy.integrate import cumulative_trapezoid

    tr = run("m0", scenario)
    t, m = np.asarray(tr.t), np.asarray(tr.state("m_ch"))
    load, exh = _valve_flows(tr)
    through = cumulative_trapezoid(load - exh, t, initial=0.0)
    dm = m - m[0]
    assert np.max(np.abs(dm)) > 3e-3  # about the whole chamber charge moves
    assert np.max(np.abs(through - dm)) < 2e-4 * np.max(np.abs(dm)), np.max(np.abs(through - dm)) / np.max(np.abs(dm))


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
    # columns 0-3: the four coil currents (2.69), in the order sl, bl, se, be
    # (caught: the columns swapped or the armature strokes in place of the currents)
    for k, name in enumerate(("i_sl", "i_bl", "i_se", "i_be")):
        assert np.array_equal(y[:, k], np.asarray(tr.state(name))), name
    assert np.max(y[:, 0]) > 1.0 and np.max(y[:, 1]) > 1.0  # the load valves are driven here
    assert np.array_equal(y[:, 4], np.asarray(tr.state("p_ch"))) and np.array_equal(y[:, 5], np.asarray(tr.state("x_pst")))
    assert np.all(y[:, 6] == 24.0) and np.all(y[:, 7] == 9.5e5)

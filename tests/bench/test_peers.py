"""The benchmark's peer models (bench/peers.py: M0, M1, M2 written again outside epcjax, for
scipy and CasADi) agree with epcjax: right-hand sides at sampled states, and trajectories."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epcjax

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import peers  # noqa: E402  (bench/peers.py; needs casadi, a dev dependency)


def _states(name, rng, n):
    """States across the switching bands: valves seated/moving/at the stop, piston stuck/moving."""
    if name != "m0":
        return [np.array([rng.uniform(1e5, 8e5), rng.uniform(-0.2, 0.2), rng.uniform(0, 0.02)]) for _ in range(n)]
    out = []
    for k in range(n):
        y = np.zeros(16)
        y[0:12:3] = rng.uniform(0.0, 2.5, 4) * (rng.uniform(size=4) > 0.2)
        y[1:12:3] = rng.normal(0.0, 0.3, 4)
        x_lim2 = np.array([0.8e-3, 1.0e-3, 0.8e-3, 1.0e-3])
        y[2:12:3] = rng.choice([-1e-6, 2e-7, 5e-4, 1.0], 4) * np.where(rng.uniform(size=4) > 0.5, x_lim2, 1e-3)
        y[12] = rng.uniform(6e-4, 5e-3)
        y[13] = rng.uniform(1e5, 8e5)
        y[14] = rng.choice([0.0, 3e-5, -1e-4, 0.05])
        y[15] = rng.uniform(-2e-3, 0.026)
        out.append(y)
    return out


@pytest.mark.parametrize("name", ["m0", "m1", "m2"])
def test_rhs_agrees(name):
    rng = np.random.default_rng(6)
    model = epcjax.make_model(name)
    vf = jax.jit(lambda y, md: model.vector_field(0.0, y, md if name != "m2" else 0.0))
    z, p, rhs = peers._casadi_ode(name)
    import casadi as ca

    f_ca = ca.Function("f", [z, p], [rhs])
    sc = peers.SCALE[name]
    for y in _states(name, rng, 40):
        md = rng.integers(0, 2, 4).astype(float)
        if name == "m2":  # M2's input is sigma_v: compare with the ideal-valve flow the peer uses
            u = epcjax.IdealValveFlow(epcjax.DutySchedule.constant(md, allow_ic1=True))
            ref = np.asarray(model.vector_field(0.0, jnp.asarray(y), u(0.0, jnp.asarray(y), model)))
        else:
            ref = np.asarray(vf(jnp.asarray(y), jnp.asarray(md)))
        got = np.asarray(peers.RHS[name](peers.FloatOps, list(y), list(md), peers.NOMINAL))
        got_ca = np.asarray(f_ca(y / sc, md)).ravel() * sc
        tol = 1e-9 * (np.abs(ref) + np.abs(ref).max() * 1e-6 + 1e-300)
        assert np.all(np.abs(got - ref) <= tol), (y, got, ref)
        assert np.all(np.abs(got_ca - ref) <= tol), (y, got_ca, ref)


@pytest.mark.parametrize("name", ["m1", "m2"])
def test_trajectories_agree(name):
    """CVODES on the peer model and epcjax (Rodas5P), both tight, on the clutching scenario."""
    ref = peers.CasadiPeer(name, rtol=1e-10, atol=1e-10).solve()
    tr = epcjax.simulate(epcjax.make_model(name), "clutching", n_save=peers.N_SAVE,
                         config=epcjax.SolverConfig(solver="rodas5p", rtol=1e-10, atol=1e-10))  # fmt: skip
    assert peers.error(np.asarray(tr.y), ref.y, name) < 1e-7


def test_scipy_peer_runs():
    r = peers.ScipyPeer("m2", "LSODA", rtol=1e-6, atol=1e-6).solve()
    ref = peers.CasadiPeer("m2", rtol=1e-10, atol=1e-10).solve()
    assert peers.error(r.y, ref.y, "m2") < 1e-4


# Short parts of three scenarios, from their initial states: the valves' switch-on (and in
# clutching the load valves' switch-off at 0.24 s with the avalanche, release and closing).
M0_PARTS = {"disengage-small": 0.1, "engage-both": 0.1, "clutching": 0.3}


@pytest.mark.parametrize("scenario", list(M0_PARTS))
def test_m0_trajectories_agree_with_the_cvodes_peer(scenario):
    """M0 against CVODES on the peer model (bench/peers.py: M0 written again without project
    imports, the same smooth switches and default widths), both at rtol = atol = 1e-10, every
    one of the 16 states (currents included), on the session's output grid (N_SAVE; the solve
    reuses the scenario runs' compilation).

    Measured (largest over states of the RMS difference in units of the state scale,
    `peers.error`): 8e-9 (disengage-small), 3e-9 (engage-both), 1.8e-8 (clutching to 0.3 s);
    largest single difference 9e-7 (v_bl at its stop). Bounds 1e-7 RMS and 1e-5 pointwise.
    Caught (epcjax changed, the peer not): the contact damping k_cv 400 -> 440 N s/m (RMS 4e-4
    to 6e-4), the smoothing widths doubled (9e-4 to 9e-3), R_mag + 0.1 % (9e-4).
    """
    from tests.conftest import N_SAVE

    t1 = M0_PARTS[scenario]
    ref = peers.CasadiPeer("m0", rtol=1e-10, atol=1e-10, scenario=scenario, t1=t1, n_save=N_SAVE).solve()
    tr = epcjax.simulate(epcjax.make_model("m0"), scenario, t1=t1, n_save=N_SAVE,
                         config=epcjax.SolverConfig(rtol=1e-10, atol=1e-10))  # fmt: skip
    np.testing.assert_allclose(np.asarray(tr.t), ref.t, rtol=0, atol=1e-15)
    y = np.asarray(tr.y)
    assert peers.error(y, ref.y, "m0") < 1e-7
    assert np.max(np.abs(y - ref.y) / peers.SCALE["m0"]) < 1e-5
    # the part is not trivial: the valves move and the chamber pressure changes
    assert np.ptp(ref.y[:, 13]) > 1e4 and np.max(np.abs(ref.y[:, 0:12:3])) > 1.0

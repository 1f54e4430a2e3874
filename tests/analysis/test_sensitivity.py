"""S(t) by forward mode, the sensitivity equation (4.38), finite differences and reverse mode."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from analysis_helpers import GRAD_SCALE, M1_NAMES, load_runs, span_error
from hypothesis import given, settings
from hypothesis import strategies as st

from epcjax.analysis import sensitivity as sens

# Observed agreement is ~1e-8 (M2, M1) in units of the state's range per 100 % parameter change;
# the bounds leave a factor of 100 for the finite differences' own error. A wrong term in the
# sensitivity equation or a broken tangent gives errors of order 1.
BOUND_FD = 1e-6
BOUND_AD = 1e-7  # forward vs equation: both autodiff, both at rtol 1e-10


def _check(runs, model, bound_fd=BOUND_FD, bound_ad=BOUND_AD):
    f, e, d = runs["forward"], runs["equation"], runs["fd"]
    assert f.S.shape == (f.t.size, model.n_states, len(f.param_names))
    for r in runs.values():
        assert r.result_code == 0 and np.all(np.isfinite(r.S))
    assert np.max(np.abs(f.S)) > 0
    err_fe = span_error(f.S, e.S, f.lam, f.y, model.state_scale)
    err_fd = span_error(f.S, d.S, f.lam, f.y, model.state_scale)
    err_ed = span_error(e.S, d.S, f.lam, f.y, model.state_scale)
    assert err_fe.max() < bound_ad, err_fe
    assert err_fd.max() < bound_fd, err_fd
    assert err_ed.max() < bound_fd, err_ed


def test_m2_forward_equation_fd_agree(worker):
    """M2, the first 50 ms of m2-disengage-max, the six parameters of Fig. 4.2 (background job)."""
    runs, z = load_runs(f"{worker('m2')['_dir']}/m2.npz", sens.FIG42_PARAMS)
    _check(runs, SimpleNamespace(n_states=3, state_scale=z["scale"]))


def test_m1_forward_equation_fd_agree(worker):
    """M1 disengage-both 40-120 ms (valves open at 50 ms), alpha, k_pst, mu_pst; computed in the
    background job that also runs the sharded sweep (`_worker.py`)."""
    runs, z = load_runs(f"{worker('sharding')['_dir']}/m1.npz", M1_NAMES)
    _check(runs, SimpleNamespace(n_states=3, state_scale=z["scale"]))


ACTUATED_M0 = [0, 1, 2, 3, 4, 5, 12, 13, 14, 15]  # sl, bl valves, chamber and piston


def test_m0_forward_equation_fd_agree(worker):
    """M0, alpha and R_mag, 45-58 ms of disengage-both (the load valves switch on), Tsit5.

    What the run shows (and this test pins down):
    * the sensitivity equation agrees with central differences to ~1e-6 (alpha) and ~1e-5 (R_mag)
      of the state range per 100 % parameter change on the actuated valves, chamber and piston;
    * jacfwd through the adaptive solve matches them for alpha (1e-6), but for R_mag it is off
      by up to 2e-3: R_mag sets the armature's contact with its stop (a stiff, 1 um smoothing
      band), where S has a sharp transient; the step sizes are controlled on x only, so the
      differentiated discrete solution under-resolves S there. The augmented ODE controls the
      error of S as well.
    * The closed exhaust valves (se, be) move by < 2e-5 m/s; their sensitivities are below the
      finite differences' noise and are compared between the two autodiff methods only.
    """
    res = worker("m0")
    z = {**np.load(f"{res['_dir']}/result.npz"), **np.load(f"{worker('m0_equation')['_dir']}/result.npz")}
    for k in ("S_forward", "S_equation", "S_fd"):
        assert np.all(np.isfinite(z[k]))
    assert np.max(np.abs(z["S_forward"][:, 13, :])) > 0  # p_ch responds to both
    err_ed = span_error(z["S_equation"], z["S_fd"], z["lam"], z["y"], z["scale"])
    err_fd = span_error(z["S_forward"], z["S_fd"], z["lam"], z["y"], z["scale"])
    err_fe = span_error(z["S_forward"], z["S_equation"], z["lam"], z["y"], z["scale"])
    # Observed (two XLA builds of the same code): alpha <= 3e-6; R_mag: equation vs FD 7e-6..6e-5,
    # forward vs both 4e-4..2e-3. The bounds leave a factor of about 3.
    assert err_ed[ACTUATED_M0, 0].max() < 1e-5, err_ed  # alpha
    assert err_fd[ACTUATED_M0, 0].max() < 1e-5, err_fd
    assert err_fe[:, 0].max() < 1e-5, err_fe  # alpha, all 16 states
    assert err_ed[ACTUATED_M0, 1].max() < 2e-4, err_ed  # R_mag
    assert err_fd[ACTUATED_M0, 1].max() < 5e-3, err_fd  # R_mag: the forward-mode limitation above
    assert err_fe[:, 1].max() < 5e-3, err_fe


def test_reverse_gradient_matches_contracted_jacfwd(worker):
    """jax.grad of a scalar loss (checkpointed adjoint) == J^T dL/dy from jacfwd (M2, 50 ms)."""
    res = worker("m2")
    runs, _ = load_runs(f"{res['_dir']}/m2.npz", sens.FIG42_PARAMS)
    f = runs["forward"]
    scale = np.asarray(GRAD_SCALE)
    dL_dy = 2.0 * f.y / scale**2 / f.y.size
    expected = np.einsum("tn,tnp->p", dL_dy, f.S)
    assert res["gradient_value"] == pytest.approx(float(np.mean((f.y / scale) ** 2)), rel=1e-12)
    np.testing.assert_allclose(res["gradient"], expected, rtol=1e-8, atol=1e-10 * np.max(np.abs(expected)))


def test_x_pst_more_sensitive_to_A_pst_than_k_pst_both_directions(worker):
    """Part of Fig. 4.2: x_pst depends more on A_pst than on k_pst, both directions (full
    maximal-flow runs at the working tolerance); the ranking itself is the next test."""
    for scenario, s in worker("m2")["normed_working"].items():
        assert s["A_pst"]["x_pst"] > 3.0 * s["k_pst"]["x_pst"], (scenario, s)
        assert s["A_pst"]["p_ch"] > s["k_pst"]["p_ch"], (scenario, s)


def test_x_pst_ranking_of_fig_4_2_against_the_thesis(worker):
    """Fig. 4.2's ranking: the six parameters ordered by their normed sensitivity (4.40) averaged
    over the three states and both maximal-flow runs (as bench/results/analysis/fig42 ranks
    them), against the thesis' order `THESIS_ORDER`. A_pst and V_d are the top two, as in the
    thesis, and Kendall's tau (computed here by scipy) is >= 11/15 = 0.73: at most two of the 15
    pairs discordant (today exactly two: T_amb/p_amb and k_pst/m_pst swapped).

    Mutations run (each alone, in a scratch copy of the package, the background job included;
    unmutated the test passes):
    * `ranking` sorting ascending (``key=lambda k: scores[k]``): fails at the top-two check, order
      m_pst, k_pst, p_amb, T_amb, V_d, A_pst (its tau against the thesis would be -11/15);
    * lambda left out of (4.40) in `normed_index` (``s = rms / safe[:, None]``): fails at the
      top-two check, order V_d, A_pst, T_amb, m_pst, k_pst, p_amb (tau 7/15, under the bound too).
    The 1/T of (4.40) left out is common to all parameters of a run and leaves this ranking as
    it is (run: the test passes); the next test catches it."""
    from scipy.stats import kendalltau

    normed = worker("m2")["normed_working"]
    assert set(normed) == {"m2-disengage-max", "m2-engage-max"}
    mean = {p: float(np.mean([normed[sc][p][x] for sc in normed for x in ("p_ch", "v_pst", "x_pst")]))
            for p in sens.FIG42_PARAMS}  # fmt: skip
    order = sens.ranking(mean)
    assert order[:2] == ["A_pst", "V_d"], order
    ranks = [order.index(p) for p in sens.THESIS_ORDER]
    tau = kendalltau(range(len(ranks)), ranks).statistic
    assert tau >= 11 / 15 - 1e-12, (order, tau)
    assert sens.kendall_tau(order, sens.THESIS_ORDER) == pytest.approx(tau, abs=1e-12)


def test_save_writes_the_cli_layout(worker):
    """`SensitivityResult.save` (what `epcjax sensitivity` writes): shapes, labels, and normed.json
    equal to (4.40) recomputed from the saved arrays."""
    out = f"{worker('m2')['_dir']}/cli"
    z = np.load(f"{out}/sensitivity.npz")
    assert z["S"].shape == (z["t"].size, 3, 6)
    assert list(z["state_names"]) == ["p_ch", "v_pst", "x_pst"]
    assert list(z["param_names"]) == list(sens.FIG42_PARAMS)
    normed = json.loads(open(f"{out}/normed.json").read())
    assert set(normed) == set(sens.FIG42_PARAMS)
    # (4.40) written again here (not `normed_index`, which wrote the file): trapezoidal rms of
    # S over [t0, t1], times |lambda|, over the state's span. Mutations of `normed_index` run
    # (each alone, scratch copy of the package, the background job included; unmutated the test
    # passes), each failing at the first entry (A_pst, p_ch), expected 0.11509:
    # lambda_i left out (``s = rms / safe[:, None]``): 5.0701; the 1/T left out (T = 0.05 s):
    # 0.025735 (a factor sqrt(T)); the rms as a mean over the samples instead of the
    # trapezoidal time average (``jnp.sqrt(jnp.mean(S**2, axis=0))``): 0.11629 (1 % off).
    t, y, S, lam = (np.asarray(z[k], float) for k in ("t", "y", "S", "lam"))
    rms = np.sqrt(np.trapezoid(S**2, t, axis=0) / (t[-1] - t[0]))  # (n, p)
    expect = rms * np.abs(lam)[None, :] / np.ptp(y, axis=0)[:, None]
    for k, p in enumerate(z["param_names"]):
        for j, x in enumerate(z["state_names"]):
            assert normed[str(p)][str(x)] == pytest.approx(float(expect[j, k]), rel=1e-9), (p, x)


def test_unknown_parameter_names_the_value_and_the_allowed_ones(m2):
    with pytest.raises(KeyError, match="A_piston.*allowed: .*A_pst"):
        sens.make_problem(m2, "m2-disengage-max", ["A_piston"])
    with pytest.raises(ValueError, match="t1 > t0"):
        sens.make_problem(m2, "m2-disengage-max", ["A_pst"], t0=0.1, t1=0.05)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.1, 10.0), min_size=3, max_size=3), st.lists(st.floats(0.1, 10.0), min_size=2, max_size=2),
       st.integers(0, 1000))  # fmt: skip
def test_normed_index_is_unit_free(c_state, c_param, seed):
    """(4.40) does not change when a state or a parameter is expressed in other units."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 0.3, 31)
    y = np.cumsum(rng.standard_normal((31, 3)), axis=0)
    S = rng.standard_normal((31, 3, 2))
    lam = rng.uniform(0.5, 2.0, 2)
    c_s, c_p = np.asarray(c_state), np.asarray(c_param)
    s0 = np.asarray(sens.normed_index(t, y, S, lam))
    s1 = np.asarray(sens.normed_index(t, y * c_s, S * c_s[None, :, None] / c_p[None, None, :], lam * c_p))
    np.testing.assert_allclose(s1, s0, rtol=1e-12)


def test_normed_index_closed_form():
    """S = a t on [0, T] has rms |a| T / sqrt(3); x from 0 to 2 gives s = |a| T lam / (2 sqrt 3)."""
    t = np.linspace(0.0, 2.0, 20001)
    y = np.stack([t, t], axis=1)
    S = np.stack([3.0 * t, -1.5 * t], axis=1)[:, :, None]
    s = np.asarray(sens.normed_index(t, y, S, np.asarray([0.5])))
    np.testing.assert_allclose(s[0], [3.0 * 2 * 0.5 / (2 * np.sqrt(3)), 1.5 * 2 * 0.5 / (2 * np.sqrt(3))], rtol=1e-7)


@settings(max_examples=30, deadline=None)
@given(st.permutations(list(sens.THESIS_ORDER)), st.permutations(list(sens.THESIS_ORDER)))
def test_kendall_tau_equals_scipys(a, b):
    """Against scipy.stats.kendalltau of the two rank vectors (no ties). Caught: discordant pairs
    counted twice, the denominator n^2 instead of n (n - 1) / 2."""
    from scipy.stats import kendalltau

    ref = kendalltau([a.index(n) for n in a], [b.index(n) for n in a]).statistic
    assert sens.kendall_tau(a, b) == pytest.approx(ref, abs=1e-12)


def test_kendall_tau():
    assert sens.kendall_tau(sens.THESIS_ORDER, sens.THESIS_ORDER) == 1.0
    assert sens.kendall_tau(sens.THESIS_ORDER, sens.THESIS_ORDER[::-1]) == -1.0
    # One adjacent swap among 6 names: 1 of the 15 pairs discordant, tau = (14 - 1) / 15.
    swapped = list(sens.THESIS_ORDER)
    swapped[2], swapped[3] = swapped[3], swapped[2]
    assert len(swapped) == 6
    assert sens.kendall_tau(sens.THESIS_ORDER, swapped) == pytest.approx(13 / 15)
    assert sens.kendall_tau(swapped, sens.THESIS_ORDER) == pytest.approx(13 / 15)

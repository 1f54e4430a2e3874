"""Identification: recovery from noise-free data, the deviation residual, identifiability."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from epcjax.analysis import identify as idf
from epcjax.analysis.deviation import l2_deviation


def test_m0_identification_recovers_truth_noise_free(worker):
    """alpha and R_mag of M0 (Table A.1 "UK") from its own noise-free outputs (2.69) on 45-58 ms of
    disengage-both, started 5-6 % off: recovered within 1 % (the fit reaches the solver's noise).
    Computed by the M0 background job (`_worker.py`) through the same forward-mode executable as
    its sensitivity check; the full identification (nine UK parameters screened, Table 2.7 noise,
    0.2 s) is ``epcjax identify --task m0``."""
    fit = worker("m0")["identify"]
    rows = {r["name"]: r for r in fit["parameters"]}
    assert set(rows) == {"alpha", "R_mag"} and all(r["free"] for r in rows.values())
    for r in rows.values():
        assert abs(r["init"] / r["true"] - 1.0) > 0.04  # it really had to move
        assert abs(r["rel_error"]) < 1e-2, rows
        assert 0 < r["rel_std"] < np.inf
    hist = fit["loss_history"]
    assert hist[-1] < 1e-6 * hist[0], hist
    assert fit["final_result_code"] == 0


def test_deviation_residual_is_the_l2_index():
    """0.5 |r|^2 of `DeviationResidual` == 0.5 (eps_p^2 + eps_x^2) with eps of (3.3)."""
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 1.4, 141)
    ref = np.stack([2e5 + 1e5 * np.sin(3 * t), 1e5 * np.ones_like(t), 5e-3 + 4e-3 * np.cos(2 * t)], axis=1)
    y = ref * (1 + 0.02 * rng.standard_normal(ref.shape))
    res = idf.DeviationResidual(jnp.asarray(t), jnp.asarray(ref[:, [0, 2]]), (0, 2))
    r = np.asarray(jax.jit(lambda yy: res(None, yy))(jnp.asarray(y)))  # one compilation, not op by op
    e_p = float(l2_deviation(t, ref[:, 0], y[:, 0]))
    e_x = float(l2_deviation(t, ref[:, 2], y[:, 2]))
    assert 0.5 * r @ r == pytest.approx(0.5 * (e_p**2 + e_x**2), rel=1e-12)


def test_identifiability_drops_null_and_collinear_columns():
    rng = np.random.default_rng(0)
    a, b, c = rng.standard_normal((3, 200))
    J = np.stack([a, b, 2.0 * b, np.zeros(200), c], axis=1) * 30.0  # k_ht, A_ht: product only
    info = idf.identifiability(J, ["alpha", "k_ht", "A_ht", "c_pst", "k_pst"])
    assert "c_pst" in info["fixed"] and ("k_ht" in info["fixed"]) != ("A_ht" in info["fixed"])
    assert set(info["free"]) >= {"alpha", "k_pst"}
    assert np.all(info["rel_std"][[0, 4]] < 0.1)

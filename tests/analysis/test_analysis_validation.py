"""Bad arguments of the analysis entry points raise a ValueError naming the argument, the value and
what is allowed, before any solve or compilation."""

from __future__ import annotations

import numpy as np
import pytest

from epcjax.analysis import identify as idf
from epcjax.analysis import sensitivity as sens
from epcjax.analysis import sweep as sw


@pytest.fixture(scope="module")
def problem(m2):
    return sens.make_problem(m2, "m2-disengage-max", ["A_pst", "V_d", "x_lim1"], n_save=11)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"init": {"A_pst": 1e-3, "Vd": 1e-3}}, r"init sets \['Vd'\].*not among.*'V_d'"),
        ({"init": [1e-3]}, r"init must be a dict.*list"),
        ({"init": {"A_pst": 0.0}}, r"init\['A_pst'\] must be finite and > 0.*log.*got 0\.0"),
        ({"init": {"A_pst": -1e-3}}, r"init\['A_pst'\] must be finite and > 0.*got -0\.001"),
        ({"init": {"A_pst": float("nan")}}, r"init\['A_pst'\] must be a finite number, got nan"),
        ({"init": {"A_pst": "big"}}, r"init\['A_pst'\] must be a finite number, got 'big'"),
        ({"free": ()}, r"free must name at least one of.*'A_pst'.*got \(\)"),
        ({"free": "A_pst"}, r"free must be a sequence of symbols.*\('A_pst',\)"),
        ({"free": ("A_pst", "A_pst")}, r"free parameters must be distinct"),
        ({"free": ("k_pst",)}, r"free parameter 'k_pst' is not among"),
        ({"free": ("A_pst", "x_lim1")}, r"nominal value of free parameter 'x_lim1' must be finite and > 0.*got 0\.0"),
        ({"free": ("A_pst",), "max_iter": -1}, r"max_iter must be an integer >= 0, got -1"),
        ({"free": ("A_pst",), "max_iter": 2.5}, r"max_iter must be an integer >= 0, got 2\.5"),
        ({"free": ("A_pst",), "patience": 0}, r"patience must be an integer >= 1, got 0"),
        ({"free": ("A_pst",), "gtol": -1e-9}, r"gtol must be a finite number >= 0, got -1e-09"),
        ({"free": ("A_pst",), "gtol": float("nan")}, r"gtol must be a finite number >= 0, got nan"),
        ({"free": ("A_pst",), "ftol": -1.0}, r"ftol must be a finite number >= 0, got -1\.0"),
        ({"free": ("A_pst",), "damping": 0.0}, r"damping must be a finite number > 0, got 0\.0"),
        ({"free": ("A_pst",), "damping": float("inf")}, r"damping must be a finite number > 0, got inf"),
    ],
)
def test_fit_rejects_bad_arguments(problem, kwargs, match):
    # The checks run before the first evaluation, so no residual (and no solve) is needed.
    with pytest.raises(ValueError, match=match):
        idf.fit(problem, None, progress=False, **kwargs)


def test_gradient_checks_lam_shape(problem):
    with pytest.raises(ValueError, match=r"lam needs shape \(3,\) for \('A_pst', 'V_d', 'x_lim1'\), got \(2,\)"):
        sens.gradient(problem, lambda tr: tr.y[-1, 0], lam=[1e-3, 1e-3])


def _normed_args(n_t=5, n=2, p=3):
    return np.linspace(0.0, 1.0, n_t), np.ones((n_t, n)), np.ones((n_t, n, p)), np.ones(p)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"t": np.zeros(1), "y": np.ones((1, 2)), "S": np.ones((1, 2, 3))}, r"at least 2 points, got shape \(1,\)"),
        ({"t": np.zeros(0), "y": np.ones((0, 2)), "S": np.ones((0, 2, 3))}, r"at least 2 points, got shape \(0,\)"),
        ({"t": np.full(5, 0.3)}, r"t\[-1\] > t\[0\].*t\[0\] = 0\.3, t\[-1\] = 0\.3"),
        ({"t": np.linspace(1.0, 0.0, 5)}, r"t\[-1\] > t\[0\]"),
        ({"t": np.asarray([0.0, 0.1, 0.2, 0.3, np.nan])}, r"positive finite interval"),
        ({"S": np.ones((4, 2, 3))}, r"S must have shape \(n_t, n, p\) = \(5, n, p\).*\(4, 2, 3\)"),
        ({"y": np.ones((5, 3))}, r"y must have shape \(n_t, n\) = \(5, 2\).*got \(5, 3\)"),
        ({"lam": np.ones(1)}, r"lam must have shape \(p,\) = \(3,\).*got \(1,\)"),
    ],
)
def test_normed_index_rejects_bad_grids_and_shapes(change, match):
    t, y, S, lam = _normed_args()
    args = {"t": t, "y": y, "S": S, "lam": lam, **change}
    with pytest.raises(ValueError, match=match):
        sens.normed_index(**args)


@pytest.mark.parametrize(
    ("a", "b", "match"),
    [
        (["A_pst", "V_d", "p_amb"], ["A_pst", "V_d", "T_amb"],
         r"only in order_a \['p_amb'\], only in order_b \['T_amb'\]"),
        (["A_pst", "V_d"], ["A_pst", "V_d", "T_amb"], r"only in order_a \[\], only in order_b \['T_amb'\]"),
        (["A_pst", "A_pst", "V_d"], ["A_pst", "V_d"], r"order_a repeats \['A_pst'\]"),
        (["A_pst", "V_d"], ["V_d", "V_d", "A_pst"], r"order_b repeats \['V_d'\]"),
    ],
)
def test_kendall_tau_rejects_different_name_sets(a, b, match):
    with pytest.raises(ValueError, match=match):
        sens.kendall_tau(a, b)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"devices": []}, r"devices must list at least one device.*got \[\]"),
        ({"chunk_size": 0}, r"chunk_size must be an integer >= 1, got 0"),
        ({"chunk_size": -4}, r"chunk_size must be an integer >= 1, got -4"),
        ({"chunk_size": 2.5}, r"chunk_size must be an integer >= 1, got 2\.5"),
        ({"chunk_size": "8"}, r"chunk_size must be an integer >= 1, got '8'"),
    ],
)
def test_sweep_rejects_bad_devices_and_chunk_size(m2, kwargs, match):
    with pytest.raises(ValueError, match=match):
        sw.sweep(m2, "m2-disengage-max", grid={"V_d": [1e-3, 2e-3]}, progress=False, **kwargs)

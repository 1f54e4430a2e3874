"""Constants and helpers shared by the analysis tests (a module with a unique name: several test
directories have a ``conftest.py`` of their own)."""

from __future__ import annotations

import numpy as np

import epcjax

N_SAVE = 51  # one output-grid length for every M2 problem (one executable per method)
N_SAVE_M1 = 81
TIGHT = epcjax.SolverConfig(solver="tsit5", rtol=1e-10, atol=1e-10)
FD_TIGHT = epcjax.SolverConfig(solver="tsit5", rtol=1e-12, atol=1e-12)
WORKING = epcjax.SolverConfig(solver="tsit5", rtol=1e-7, atol=1e-7)
GRAD_SCALE = (1e5, 0.1, 1e-2)  # state scales of the scalar loss of the reverse-mode test
M1_NAMES = ("alpha", "k_pst", "mu_pst")  # Table A.1 "UK": also fitted in the identification test


def span_error(S_a, S_b, lam, y, scale):
    """max over t of |S_a - S_b| |lambda| / span(x), shape (n_states, n_params); a state that
    does not move is measured against its solver scale."""
    S_a, S_b, y = np.asarray(S_a), np.asarray(S_b), np.asarray(y)
    span = np.ptp(y, axis=0)
    span = np.where(span > 0, span, np.asarray(scale))
    return np.max(np.abs(S_a - S_b), axis=0) * np.abs(np.asarray(lam))[None, :] / span[:, None]


def load_runs(path, names):
    """The forward / equation / fd results a background job saved (``_worker.py``) as objects
    with the attributes the comparisons use."""
    from types import SimpleNamespace

    z = np.load(path)
    return {k: SimpleNamespace(S=z[f"S_{k}"], result_code=int(z[f"code_{k}"]), lam=z["lam"], y=z["y"], t=z["t"],
                               param_names=tuple(names)) for k in ("forward", "equation", "fd")}, z  # fmt: skip

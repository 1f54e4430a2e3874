"""Shared pieces of the peer benchmarks (work precision, throughput, gradients): epcjax
configurations, runners, references and the error measure."""

from __future__ import annotations

import statistics
import time

import jax
import numpy as np

import epcjax
import peers

TOLS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9)
REF_TOL = 1e-11

# epcjax configurations by label: (solver, root finder)
CONFIGS = {
    "epcjax rodas5p": ("rodas5p", "newton"),
    "epcjax rodas4": ("rodas4", "newton"),
    "epcjax ros34pw2": ("ros34pw2", "newton"),
    "diffrax kvaerno5+newton": ("kvaerno5", "newton"),
    "diffrax kvaerno5+chord": ("kvaerno5", "chord"),
    "diffrax kvaerno3+newton": ("kvaerno3", "newton"),
    "diffrax tsit5": ("tsit5", "newton"),
}
EPCJAX_METHODS = {
    "m0": ("epcjax rodas5p", "epcjax rodas4", "epcjax ros34pw2", "diffrax kvaerno5+newton", "diffrax kvaerno5+chord", "diffrax kvaerno3+newton"),
    "m1": ("epcjax rodas5p", "epcjax rodas4", "diffrax kvaerno5+newton", "diffrax tsit5"),
    "m2": ("epcjax rodas5p", "diffrax tsit5", "diffrax kvaerno5+newton"),
}
PEER_METHODS = ("casadi cvodes", "casadi idas", "scipy LSODA", "scipy BDF", "scipy Radau")


def config(label: str, tol: float, **kw) -> epcjax.SolverConfig:
    solver, root = CONFIGS[label]
    return epcjax.SolverConfig(solver=solver, root_finder=root, rtol=tol, atol=tol, **kw)


def epcjax_runner(model_name: str, label: str, tol: float, **kw):
    """A callable running the clutching scenario; returns (y (n_t, n), steps, rejected)."""
    model = epcjax.make_model(model_name)
    cfg = config(label, tol, **kw)

    def run():
        tr = epcjax.simulate(model, "clutching", n_save=peers.N_SAVE, config=cfg, throw=False)
        tr.y.block_until_ready()
        if int(tr.result_code) != 0:
            raise RuntimeError(f"{label} failed at rtol {tol}: {epcjax.solve.result_message(int(tr.result_code))}")
        return np.asarray(tr.y), int(tr.num_steps), int(tr.num_rejected)

    return run


def peer_runner(model_name: str, label: str, tol: float):
    if label.startswith("casadi"):
        p = peers.CasadiPeer(model_name, plugin=label.split()[1], rtol=tol, atol=tol)
    else:
        p = peers.ScipyPeer(model_name, method=label.split()[1], rtol=tol, atol=tol)

    def run():
        r = p.solve()
        return r.y, r.nsteps, r.extra.get("nfev", -1)

    return run


def runner(model_name: str, label: str, tol: float, **kw):
    if label in CONFIGS:
        return epcjax_runner(model_name, label, tol, **kw)
    return peer_runner(model_name, label, tol)


_REFS: dict[str, np.ndarray] = {}


def reference(model_name: str) -> np.ndarray:
    """CVODES at rtol = atol = 1e-11 (scaled states) on the output grid."""
    if model_name not in _REFS:
        _REFS[model_name] = peers.CasadiPeer(model_name, rtol=REF_TOL, atol=REF_TOL).solve().y
    return _REFS[model_name]


def measure(fn, repeats: int | None = None, budget_s: float = 30.0):
    """Run ``fn`` once (warm-up/compile), then repeat: 5 times if a run takes < 1 s, 3 if < 5 s,
    else once more. Returns dict(first_s, median_s, min_s, walls, out)."""
    t = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t
    if repeats is None:
        repeats = 5 if first < 1.0 else 3 if first < 5.0 else 1
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - t)
        if sum(walls) > budget_s:
            break
    return dict(first_s=first, median_s=statistics.median(walls), min_s=min(walls), walls=walls, out=out)


def interleaved(fns: dict, rounds: int = 7) -> dict:
    """Median/min wall time of each callable, measured round-robin (one call of each per round,
    after one warm-up call each), so that machine load affects all alike."""
    for f in fns.values():
        f()
    walls = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            walls[k].append(time.perf_counter() - t)
    return {k: dict(median_s=statistics.median(v), min_s=min(v), walls=v) for k, v in walls.items()}


MATCH_CANDIDATES = (1e-3, 5e-4, 2e-4, 1e-4, 5e-5, 2e-5, 1e-5, 5e-6, 2e-6, 1e-6, 5e-7, 2e-7, 1e-7, 5e-8, 2e-8, 1e-8)


def matched_tolerance(model_name: str, label: str, target_error: float) -> tuple[float, float]:
    """(tol, error): the loosest of `MATCH_CANDIDATES` at which ``label`` on the nominal
    clutching run is at least as accurate as ``target_error`` (no recompilation: tolerances are
    leaves)."""
    ref = reference(model_name)
    for tol in MATCH_CANDIDATES:
        try:
            y = runner(model_name, label, tol)()[0]
        except RuntimeError:
            continue
        e = peers.error(y, ref, model_name)
        if e <= target_error:
            return tol, e
    raise RuntimeError(f"{label} on {model_name} never reached error {target_error:.2e}")


_CV_ERR: dict[str, float] = {}


def cvodes_error(model_name: str, tol: float = 1e-6) -> float:
    """CVODES' error at ``tol`` (the accuracy the comparisons match)."""
    key = f"{model_name}:{tol}"
    if key not in _CV_ERR:
        _CV_ERR[key] = peers.error(peer_runner(model_name, "casadi cvodes", tol)()[0], reference(model_name), model_name)
    return _CV_ERR[key]


def block(x):
    jax.tree_util.tree_map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready") else a, x)
    return x

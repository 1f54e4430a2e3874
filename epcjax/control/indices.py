"""Performance indices of Section 5.6 (Fig. 5.13, Table 5.1) as MODEL.md 7 defines them.

All functions take sampled signals (numpy or JAX arrays) on a common, increasing time grid and
return plain floats; crossing instants are interpolated linearly between samples, integrals are
trapezoidal over the samples.

* `step_indices`: T0-95%, T100-95%, T0-5%, T100-5% [s], each the mean over the two steps of
  the step test (time from the step until x_pst *first* reaches / falls to the level).
* `engagement_indices`: T1..T6 [s] (time from the k-th jump until x_pst enters and stays in
  the +/-5 % band around the demanded ramp) and s1..s6 [%] (largest positive error
  x_ref - x_pst during the k-th jump and ramp).
* `eps2` (5.30): |eps|_2 read as MODEL.md 7 reads it, the mean absolute error in % of X100,
  100/T int |x_ref - x_pst| dt / X100 [%]. This is the value of the spec entries
  ``eps2_step`` / ``eps2_engagement``, of `spec_pass` and of `chi`.
* `eps2_printed`: (5.30) as printed, 100 (1/T) int ((x_ref - x_pst)/mean(x_ref))^2 dt [%], and
  `eps2_rms`: the RMS over the mean reference, 100 sqrt(1/T int ((x_ref - x_pst)/mean(x_ref))^2
  dt) [%]. Reported beside eps2 (`EPS2_EXTRA_NAMES`: ``eps2_printed_step``, ``eps2_rms_step``,
  ``eps2_printed_engagement``, ``eps2_rms_engagement``); neither is a spec entry nor enters chi.
* `chi` (5.31): 1 / sqrt(sum w_i chi_i^2) with the thesis' weights over the 18 `INDEX_NAMES`.
* `actuations` (R7) and `air_mass` (R8).

A level that is never reached (or a band never kept) gives NaN: it fails its spec entry and
makes chi NaN (reported as ``null`` in JSON).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .base import X100
from .sequences import ENGAGE_JUMP_TIMES, ENGAGE_RAMP, STEP_DOWN_TIMES, STEP_UP_TIMES

STEP_NAMES = ("T0-95%", "T100-95%", "T0-5%", "T100-5%")
ENGAGE_T_NAMES = tuple(f"T{k}" for k in range(1, 7))
ENGAGE_S_NAMES = tuple(f"s{k}" for k in range(1, 7))
# Table 5.1's row order (Nr. 1..18).
INDEX_NAMES = STEP_NAMES + ("eps2_step",) + ENGAGE_T_NAMES + ENGAGE_S_NAMES + ("eps2_engagement",)
# The other two readings of (5.30), reported beside the spec entries (not in SPEC, WEIGHTS or chi).
EPS2_EXTRA_NAMES = ("eps2_printed_step", "eps2_rms_step", "eps2_printed_engagement", "eps2_rms_engagement")
UNITS = {**{n: "s" for n in STEP_NAMES + ENGAGE_T_NAMES}, **{n: "%" for n in ENGAGE_S_NAMES},
         "eps2_step": "%", "eps2_engagement": "%", **{n: "%" for n in EPS2_EXTRA_NAMES}}  # fmt: skip
# (5.31) weights, Section 5.6.1: 1 for the times, 0.75 for the overshoots, 0.01 for |eps|_2 (`eps2`).
WEIGHTS = {**{n: 1.0 for n in STEP_NAMES + ENGAGE_T_NAMES}, **{n: 0.75 for n in ENGAGE_S_NAMES},
           "eps2_step": 0.01, "eps2_engagement": 0.01}  # fmt: skip
# Spec column of Table 5.1 (R2-R5): every index must be <= its entry.
SPEC = {"T0-95%": 0.2, "T100-95%": 0.04, "T0-5%": 0.04, "T100-5%": 0.5, "eps2_step": 6.0,
        "T1": 0.10, "T2": 0.13, "T3": 0.15, "T4": 0.20, "T5": 0.30, "T6": 0.40,
        **{n: 3.0 for n in ENGAGE_S_NAMES}, "eps2_engagement": 3.0}  # fmt: skip

# Table 5.1 as printed (thesis p. 80): controller -> index -> value; "chi" is the printed row.
THESIS_TABLE: dict[str, dict[str, float]] = {}
_THESIS_ROWS = {
    "T0-95%": (0.200, 0.190, 0.168, 0.220, 0.192, 0.156, 0.198),
    "T100-95%": (0.029, 0.025, 0.025, 0.022, 0.024, 0.027, 0.032),
    "T0-5%": (0.031, 0.018, 0.015, 0.028, 0.021, 0.022, 0.030),
    "T100-5%": (0.458, 0.446, 0.445, 0.369, 0.345, 0.348, 0.399),
    "eps2_step": (6.36, 5.91, 5.97, 5.85, 5.64, 5.71, 5.70),
    "T1": (0.161, 0.080, 0.062, 0.059, 0.057, 0.057, 0.042),
    "T2": (0.193, 0.092, 0.074, 0.134, 0.112, 0.076, 0.057),
    "T3": (0.217, 0.099, 0.086, 0.146, 0.122, 0.125, 0.067),
    "T4": (0.243, 0.110, 0.099, 0.191, 0.139, 0.134, 0.084),
    "T5": (0.268, 0.146, 0.145, 0.274, 0.182, 0.184, 0.116),
    "T6": (0.284, 0.231, 0.230, 0.323, 0.209, 0.209, 0.200),
    "s1": (0.0, 0.0, 0.1, 2.4, 2.0, 0.3, 1.8),
    "s2": (0.0, 0.0, 0.0, 0.4, 0.0, 0.2, 1.3),
    "s3": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.4),
    "s4": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.3),
    "s5": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3),
    "s6": (0.0,) * 7,
    "eps2_engagement": (2.24, 1.94, 1.90, 2.01, 1.87, 1.91, 1.98),
    "chi": (0.99, 1.16, 1.18, 0.44, 0.53, 1.18, 0.38),
}
CONTROLLERS = ("LQ", "Hinf", "SMC", "SMC1", "SMC2", "SMC3", "SMC4")
for _j, _c in enumerate(CONTROLLERS):
    THESIS_TABLE[_c] = {k: v[_j] for k, v in _THESIS_ROWS.items()}
THESIS_SPEC_CHI = 0.16


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def first_crossing(t, x, t0: float, level: float, rising: bool, t_end: float = np.inf) -> float:
    """Time after ``t0`` [s] until ``x`` first reaches ``level`` (``rising``: x >= level,
    else x <= level) within [t0, t_end]; NaN if it does not. Linear interpolation."""
    t, x = _np(t), _np(x)
    m = (t >= t0) & (t <= t_end)
    tt, xx = t[m], x[m]
    if tt.size == 0:
        return float("nan")
    hit = xx >= level if rising else xx <= level
    if not hit.any():
        return float("nan")
    i = int(np.argmax(hit))
    if i == 0:
        return float(tt[0] - t0)
    x0, x1 = xx[i - 1], xx[i]
    frac = (level - x0) / (x1 - x0) if x1 != x0 else 1.0
    return float(tt[i - 1] + frac * (tt[i] - tt[i - 1]) - t0)


def settling_time(t, x, x_ref, t0: float, t1: float, band: float) -> float:
    """Time after ``t0`` [s] from which |x_ref - x| <= band holds until ``t1``; NaN if the band
    is left at the end of the window. Linear interpolation of the last exit."""
    t, e = _np(t), _np(x_ref) - _np(x)
    m = (t >= t0) & (t < t1)
    tt, ee = t[m], np.abs(e[m])
    if tt.size == 0:
        return float("nan")
    out = ee > band
    if not out.any():
        return 0.0
    i = int(np.nonzero(out)[0][-1])
    if i == tt.size - 1:
        return float("nan")
    e0, e1 = ee[i], ee[i + 1]
    frac = (e0 - band) / (e0 - e1) if e0 != e1 else 1.0
    return float(tt[i] + frac * (tt[i + 1] - tt[i]) - t0)


def step_indices(t, x_pst, x100: float = X100) -> dict[str, float]:
    """T0-95%, T100-95%, T0-5%, T100-5% [s] of the step test (means over its two steps)."""
    up, down = STEP_UP_TIMES, STEP_DOWN_TIMES
    t_end = float(_np(t)[-1])
    res = {}
    for name, times, frac, rising in (("T0-95%", up, 0.95, True), ("T0-5%", up, 0.05, True),
                                      ("T100-95%", down, 0.95, False), ("T100-5%", down, 0.05, False)):  # fmt: skip
        vals = []
        for t0 in times:
            if t0 >= t_end:  # a shortened run (--quick): only the steps it contains
                continue
            nxt = [tt for tt in sorted(up + down) if tt > t0]  # the window ends at the next step
            vals.append(first_crossing(t, x_pst, t0, frac * x100, rising, nxt[0] if nxt else np.inf))
        res[name] = float(np.mean(vals)) if vals else float("nan")
    return {n: res[n] for n in STEP_NAMES}


def engagement_indices(t, x_pst, x_ref, x100: float = X100) -> dict[str, float]:
    """T1..T6 [s] (enter and stay in the +/-5 % band) and s1..s6 [%] of the engagement test."""
    dur = ENGAGE_RAMP[0]
    e_pct = 100.0 * (_np(x_ref) - _np(x_pst)) / x100
    t = _np(t)
    res = {}
    for k, tj in enumerate(ENGAGE_JUMP_TIMES, start=1):
        res[f"T{k}"] = settling_time(t, x_pst, x_ref, tj, tj + dur, 0.05 * x100)
        m = (t >= tj) & (t < tj + dur)
        res[f"s{k}"] = float(max(0.0, e_pct[m].max())) if m.any() else float("nan")
    return {n: res[n] for n in ENGAGE_T_NAMES + ENGAGE_S_NAMES}


def _error_signal(t, x_ref, x_pst, who: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """``(t, x_ref, x_pst, T)`` as float arrays after checking the grid; T = t[-1] - t[0] [s]."""
    t, xr, x = _np(t), _np(x_ref), _np(x_pst)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"{who} needs a 1-D time grid t with at least 2 samples, got shape {t.shape}")
    if xr.shape != t.shape or x.shape != t.shape:
        raise ValueError(f"{who} needs x_ref and x_pst sampled on the time grid t (shape {t.shape}), "
                         f"got shapes {xr.shape} and {x.shape}")  # fmt: skip
    T = float(t[-1] - t[0])
    if not T > 0:
        raise ValueError(f"{who} needs an increasing time grid: duration T = t[-1] - t[0] must be > 0 s, got {T!r}")
    if np.any(np.diff(t) < 0):
        k = int(np.argmax(np.diff(t) < 0))
        raise ValueError(f"{who} needs a non-decreasing time grid t, "
                         f"got t[{k}] = {float(t[k])!r} > t[{k + 1}] = {float(t[k + 1])!r}")  # fmt: skip
    return t, xr, x, T


def eps2(t, x_ref, x_pst, x100: float = X100) -> float:
    """|eps|_2 (5.30) as MODEL.md 7 reads it [%]: the mean absolute tracking error in % of X100,

        eps2 = 100/T int_{t0}^{t0+T} |x_ref - x_pst| dt / X100,  T = t[-1] - t[0],

    trapezoidal over the samples (x_ref, x_pst [m] on the grid t [s]; ``x100`` [m], > 0). The
    value of the spec entries ``eps2_step`` / ``eps2_engagement`` (<= 6 % / 3 %) and of chi.
    NaN samples give NaN (a failed spec entry)."""
    t, xr, x, T = _error_signal(t, x_ref, x_pst, "eps2")
    x100 = float(x100)
    if not (np.isfinite(x100) and x100 > 0):
        raise ValueError(f"eps2 normalises by x100, which must be a finite stroke > 0 m, got {x100!r}")
    return float(100.0 * np.trapezoid(np.abs(xr - x), t) / T / x100)  # (5.30)


def _mean_square_over_mean_ref(t, x_ref, x_pst, who: str) -> float:
    """(1/T) int ((x_ref - x_pst)/mean(x_ref))^2 dt [-], mean(x_ref) = (1/T) int x_ref dt."""
    t, xr, x, T = _error_signal(t, x_ref, x_pst, who)
    mean_ref = np.trapezoid(xr, t) / T
    if not (np.isfinite(mean_ref) and mean_ref != 0):
        raise ValueError(f"{who} normalises by mean(x_ref), which must be finite and nonzero, got {mean_ref!r}")
    return float(np.trapezoid(((xr - x) / mean_ref) ** 2, t) / T)


def eps2_printed(t, x_ref, x_pst) -> float:
    """(5.30) as printed [%]: 100 (1/T) int ((x_ref - x_pst)/mean(x_ref))^2 dt, trapezoidal.

    Reported beside `eps2` (``eps2_printed_step`` / ``eps2_printed_engagement``); not a spec
    entry and not in chi. ``mean(x_ref)`` must be finite and nonzero."""
    return 100.0 * _mean_square_over_mean_ref(t, x_ref, x_pst, "eps2_printed")


def eps2_rms(t, x_ref, x_pst) -> float:
    """RMS error over the mean reference [%]: 100 sqrt(1/T int ((x_ref - x_pst)/mean(x_ref))^2 dt).

    Reported beside `eps2` (``eps2_rms_step`` / ``eps2_rms_engagement``); not a spec entry and
    not in chi. ``mean(x_ref)`` must be finite and nonzero."""
    return float(100.0 * np.sqrt(_mean_square_over_mean_ref(t, x_ref, x_pst, "eps2_rms")))


def eps2_columns(test: str, t, x_ref, x_pst, x100: float = X100) -> dict[str, float]:
    """The three readings of (5.30) for one test (``"step"`` or ``"engagement"``) by their column
    names: ``eps2_<test>`` (`eps2`, the spec entry), ``eps2_printed_<test>``, ``eps2_rms_<test>`` [%]."""
    if test not in ("step", "engagement"):
        raise ValueError(f"test must be 'step' or 'engagement', got {test!r}")
    return {f"eps2_{test}": eps2(t, x_ref, x_pst, x100), f"eps2_printed_{test}": eps2_printed(t, x_ref, x_pst),
            f"eps2_rms_{test}": eps2_rms(t, x_ref, x_pst)}  # fmt: skip


def chi(indices: Mapping[str, float]) -> float:
    """Capability index (5.31): 1/sqrt(sum w_i chi_i^2) over the 18 `INDEX_NAMES` (times in s,
    s_k and |eps|_2 = `eps2` in %); other keys of ``indices`` are ignored."""
    total = sum(WEIGHTS[n] * float(indices[n]) ** 2 for n in INDEX_NAMES)
    return float(1.0 / np.sqrt(total)) if np.isfinite(total) and total > 0 else float("nan")


def spec_pass(indices: Mapping[str, float]) -> dict[str, bool]:
    """Per index: meets the spec column of Table 5.1 (NaN fails)."""
    return {n: bool(np.isfinite(indices[n]) and indices[n] <= SPEC[n] + 1e-12) for n in INDEX_NAMES}


def actuation_events(on, t_off, period: float) -> np.ndarray:
    """(n_intervals, 4) bool: the valve is switched on at the interval's start (R7).

    Args:
        on: (n_intervals, 4) 1 where the valve is commanded open at the interval's start.
        t_off: (n_intervals, 4) its switch-off time in the interval [s] (``period`` = stays on).
        period: the interval length [s].
    A valve that stays open across an interval boundary is not actuated again; every interval
    where a closed valve (or one switched off before the boundary) opens is one event.
    """
    on = _np(on) > 0.5
    open_at_end = on & (_np(t_off) >= period - 1e-12)
    was_open = np.vstack([np.zeros((1, on.shape[1]), bool), open_at_end[:-1]])
    return on & ~was_open


def actuations(on, t_off, period: float) -> int:
    """Valve actuations (R7): the switch-on events of `actuation_events` summed over the
    intervals and the valves."""
    return int(np.sum(actuation_events(on, t_off, period)))


def air_mass(mass_in) -> float:
    """Air taken from the supply (R8) [kg]: the cumulative load-valve mass at the end."""
    m = _np(mass_in)
    return float(m[-1] - m[0])


def all_indices(step: Mapping[str, np.ndarray], engagement: Mapping[str, np.ndarray],
                x100: float = X100) -> dict[str, float]:  # fmt: skip
    """The 18 indices (`INDEX_NAMES`), ``chi`` and the `EPS2_EXTRA_NAMES` columns from the two
    tests' signals ``{"t", "x_ref", "x_pst"}``."""
    ind = step_indices(step["t"], step["x_pst"], x100)
    ind.update(eps2_columns("step", step["t"], step["x_ref"], step["x_pst"], x100))
    ind.update(engagement_indices(engagement["t"], engagement["x_pst"], engagement["x_ref"], x100))
    ind.update(eps2_columns("engagement", engagement["t"], engagement["x_ref"], engagement["x_pst"], x100))
    out = {n: ind[n] for n in INDEX_NAMES}
    out["chi"] = chi(out)
    out.update({n: ind[n] for n in EPS2_EXTRA_NAMES})
    return out

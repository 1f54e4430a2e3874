"""Mass-flow control (Section 5.4): turning a demanded sigma_v into valve commands.

Both decompositions return, for one control interval of length T, a `ValveCommand` (which of
the valves [sl, bl, se, be] open at the interval start and when each closes) and the matching
`DutySchedule`. IC1 (no load and exhaust valve open together) holds by construction: a demand
of one sign only ever opens valves of that direction.

* `StaticDecomposition` (Section 5.4.1, Fig. 5.8): the seven valve combinations (none; sl, bl,
  sl+bl; se, be, se+be) realise seven pressure-dependent flow levels (the fully open ideal-valve
  flows (2.28) at the measured p_ch and p_sup); the command is the combination whose level is
  nearest to the demand, held for the whole interval (duties 0 or 1).
* `DynamicDecomposition` (Section 5.4.2): low-frequency PWM with period T (5 ms) and 1 us
  resolution. The small valve of the demanded direction is switched alone while its fully
  open flow sigma_m suffices; above that the small valve stays open and the big one is
  switched for the rest. The on-time t_s of a valve comes from its measured characteristic
  sigma_T/sigma_m versus t_s/T (Figs. 5.10-5.11), interpolated linearly in Delta-p = p_in - p_out
  and U_sup and inverted: t_s = T f(sigma_T/sigma_m, Delta-p, U_sup) (5.22).

* `accumulate_pulses` (not in the thesis): a sigma-delta modulator in front of a
  decomposition that merges small demands into fewer pulses (an actuation saver, R7; used by
  the env's ``"flow"`` action with ``EnvParams.pulse_fraction > 0``, docs/rl.md).

The characteristics (`ValveLUT`) are measured on M0 by `measure_lut` (a vmapped sweep, one M0
solve per (t_s/T, Delta-p, U_sup) point over several PWM periods with the chamber pressure held by a
1 m^3 chamber) and shipped as ``epcjax/data/valve_lut.npz``; `load_lut` reads them.
"""

from __future__ import annotations

import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..inputs import PAD_TIME, DutySchedule
from ..params import Params, default_params
from ..physics.ideal_valves import xi_exhaust, xi_load
from ..smoothing import DEFAULT, Smoothing
from .base import Allocator, Measurement
from .loop import ValveCommand

LUT_FILE = "valve_lut.npz"
SIZES = ("small", "big")
# The seven static combinations [sl, bl, se, be] of Fig. 5.8.
COMBINATIONS = np.array(
    [[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0], [1, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 1, 1]], dtype=float
)


def valve_max_flows(params: Params, p_ch, p_sup, sm: Smoothing = DEFAULT) -> Float[Array, "4"]:
    """Fully open ideal-valve flows [sigma_sl, sigma_bl, sigma_se, sigma_be] [kg/s] (2.28) at the
    chamber pressure p_ch and supply pressure p_sup [Pa] (the levels of Fig. 5.8)."""
    params = eqx.tree_at(lambda p: p.disturbances.p_sup, params, jnp.asarray(p_sup, dtype=float))
    xl, xe = xi_load(p_ch, params, sm), xi_exhaust(p_ch, params, sm)
    A_s, A_b = params.small.A_eff, params.big.A_eff
    return jnp.stack([A_s * xl, A_b * xl, A_s * xe, A_b * xe])


def _params_default():
    return default_params("m0")


class StaticDecomposition(Allocator):
    """Section 5.4.1: the nearest of the seven flow levels of Fig. 5.8, held over the interval.

    Attributes:
        params: the controller's knowledge of the valves (A_eff, T_amb, p_amb).
    """

    params: Params = eqx.field(default_factory=_params_default)

    def levels(self, p_ch, p_sup) -> Float[Array, "7"]:
        """The flow level [kg/s] of each combination in `COMBINATIONS` (exhaust negative)."""
        s = valve_max_flows(self.params, p_ch, p_sup)
        signed = s * jnp.array([1.0, 1.0, -1.0, -1.0])
        return jnp.asarray(COMBINATIONS) @ signed

    def command(self, sigma, meas: Measurement, T) -> ValveCommand:
        lv = self.levels(meas.p_ch, meas.p_sup)
        j = jnp.argmin(jnp.abs(sigma - lv))
        on = jnp.asarray(COMBINATIONS)[j]
        return ValveCommand(on=on, t_off=on * T)

    def __call__(self, sigma, meas: Measurement, t0, T):
        cmd = self.command(sigma, meas, T)
        return cmd.to_schedule(t0, T), cmd


class ValveLUT(eqx.Module):
    """Measured valve characteristics sigma_T/sigma_m versus t_s/T (Figs. 5.10-5.11).

    Attributes:
        duty: t_s/T grid [-], increasing from 0 to 1.
        dp: Delta-p = p_in - p_out grid [Pa], increasing.
        U_sup: supply-voltage grid [V], increasing.
        ratio: (2, n_dp, n_U, n_duty) sigma_T/sigma_m of the small (0) and big (1) valve.
        T: the PWM period the table was measured with [s].
    """

    duty: Float[Array, " nd"]
    dp: Float[Array, " np"]
    U_sup: Float[Array, " nu"]
    ratio: Float[Array, "2 np nu nd"]
    T: Float[Array, ""] = eqx.field(converter=lambda v: jnp.asarray(v, dtype=float), default=5e-3)

    def curve(self, size: int, dp, U_sup) -> Float[Array, " nd"]:
        """sigma_T/sigma_m over the duty grid at (dp, U_sup), bilinear in (dp, U_sup), clamped to
        the grid (no extrapolation)."""
        r = self.ratio[size]
        i, wi = _bracket(self.dp, dp)
        j, wj = _bracket(self.U_sup, U_sup)
        c = ((1 - wi) * (1 - wj) * r[i, j] + wi * (1 - wj) * r[i + 1, j]
             + (1 - wi) * wj * r[i, j + 1] + wi * wj * r[i + 1, j + 1])  # fmt: skip
        return c

    def ratio_at(self, size: int, duty, dp, U_sup):
        """sigma_T/sigma_m at duty t_s/T (forward table)."""
        return jnp.interp(duty, self.duty, self.curve(size, dp, U_sup))

    def duty_for(self, size: int, ratio, dp, U_sup):
        """t_s/T that realises sigma_T/sigma_m = ``ratio`` (5.22): the monotone inverse of the
        curve (flat parts resolved to their smallest duty)."""
        c = self.curve(size, dp, U_sup)
        c = jax.lax.cummax(c) + 1e-9 * self.duty  # strictly increasing for the inverse
        return jnp.interp(jnp.clip(ratio, 0.0, 1.0), c, self.duty)


def _bracket(grid, x):
    n = grid.shape[0]
    x = jnp.clip(x, grid[0], grid[-1])
    i = jnp.clip(jnp.searchsorted(grid, x, side="right") - 1, 0, n - 2)
    w = (x - grid[i]) / (grid[i + 1] - grid[i])
    return i, w


def ideal_lut() -> ValveLUT:
    """sigma_T/sigma_m = t_s/T: the characteristic of an ideal (instantaneous) valve (M1)."""
    d = jnp.linspace(0.0, 1.0, 11)
    return ValveLUT(duty=d, dp=jnp.array([0.0, 2e6]), U_sup=jnp.array([0.0, 100.0]),
                    ratio=jnp.broadcast_to(d, (2, 2, 2, 11)))  # fmt: skip


class DynamicDecomposition(Allocator):
    """Section 5.4.2: PWM with period T and on-times from the valve characteristics (5.22).

    Attributes:
        lut: the measured `ValveLUT` (default: the packaged M0 measurement).
        params: the controller's knowledge of the valves and of p_amb.
        r_min: dead band: a demand below r_min times the small valve's fully open flow opens
            nothing (below the curves' foot a pulse would not open the valve at all, R7) [-].
        resolution: on-time resolution [s] (1 us).
    """

    lut: ValveLUT = eqx.field(default_factory=lambda: load_lut())
    params: Params = eqx.field(default_factory=_params_default)
    r_min: Float[Array, ""] = eqx.field(converter=lambda v: jnp.asarray(v, dtype=float), default=0.01)
    resolution: float = eqx.field(static=True, default=1e-6)

    def command(self, sigma, meas: Measurement, T) -> ValveCommand:
        s = valve_max_flows(self.params, meas.p_ch, meas.p_sup)
        load = sigma > 0
        demand = jnp.abs(sigma)
        s_small = jnp.where(load, s[0], s[2])
        s_big = jnp.where(load, s[1], s[3])
        dp = jnp.where(load, meas.p_sup - meas.p_ch, meas.p_ch - self.params.disturbances.p_amb)
        r_small = jnp.clip(demand / s_small, 0.0, 1.0)
        r_big = jnp.clip((demand - s_small) / s_big, 0.0, 1.0)  # > 0 only once the small one is full
        d_small = jnp.where(r_small >= 1.0, 1.0, self.lut.duty_for(0, r_small, dp, meas.U_sup))
        d_big = jnp.where(r_big >= 1.0, 1.0, self.lut.duty_for(1, r_big, dp, meas.U_sup))
        d_big = jnp.where(r_big > 0.0, d_big, 0.0)
        d_small = jnp.where(r_small >= self.r_min, d_small, 0.0)
        q = self.resolution
        ts_small = jnp.round(d_small * T / q) * q
        ts_big = jnp.round(d_big * T / q) * q
        on_small = (ts_small > 0).astype(float)
        on_big = (ts_big > 0).astype(float)
        on = jnp.where(load, jnp.stack([on_small, on_big, 0.0, 0.0]), jnp.stack([0.0, 0.0, on_small, on_big]))
        t_off = jnp.where(load, jnp.stack([ts_small, ts_big, 0.0, 0.0]), jnp.stack([0.0, 0.0, ts_small, ts_big]))
        return ValveCommand(on=on, t_off=jnp.minimum(t_off, T) * on)

    def __call__(self, sigma, meas: Measurement, t0, T):
        cmd = self.command(sigma, meas, T)
        return cmd.to_schedule(t0, T), cmd


# ---------------------------------------------------------------------------------------------
# Measuring the characteristics on M0 (Figs. 5.10-5.11)
# ---------------------------------------------------------------------------------------------

MEASURE_V = 1.0  # m^3: the measurement chamber, large enough to hold p_ch during the run
MEASURE_A_PST = 1e-6  # m^2: a piston area that makes the piston force negligible


def accumulate_pulses(sigma, debt, sigma_min, sigma_max, fraction, T):
    """Sigma-delta (pulse-accumulating) modulation of a demanded mass flow, one interval.

    Not in the thesis: an actuation saver in front of the dynamic decomposition. The demanded
    mass ``sigma T`` is added to the ``debt`` (the demanded mass not yet commanded); a pulse is
    commanded only once ``|debt + sigma T|`` exceeds ``fraction T max(sigma_max, |sigma_min|)``,
    and then it commands the whole accumulated mass (clipped to the limits of the interval).
    Small demands of alternating sign (the sliding-mode chatter at a held reference) cancel in
    the debt instead of each costing a valve actuation, and a slow ramp's small exhaust demands
    are merged into fewer, longer pulses. With ``fraction = 0`` every nonzero demand is passed
    on (up to rounding), as without the modulator.

    Mass balance (exact up to rounding): ``debt_new + sigma_cmd T = debt + sigma T``, so the
    commanded mass lags the demanded one by exactly the debt. Bounded, for a demand within the
    limits (as the env's decoded actions are): ``|debt_new|`` is at most the larger of this
    interval's threshold and ``|debt|`` (a saturated pulse never grows the debt), so the debt
    never exceeds the largest threshold of the episode; the threshold follows the pressures, so
    an older debt may exceed the current one. A debt the limits cannot pay out (an exhaust debt
    at p_ch = p_amb, where sigma_min = 0) stays until a demand of the other sign cancels it
    (delaying that demand by at most the debt).

    Args:
        sigma: demanded sigma_v [kg/s]; debt: accumulated uncommanded mass [kg];
        sigma_min, sigma_max: the limits (2.28) at the measured pressures [kg/s] (sigma_min <= 0);
        fraction: the pulse threshold as a fraction of the larger limit's mass per interval [-];
        T: the control interval [s].

    Returns:
        ``(sigma_cmd, debt_new)`` [kg/s], [kg].
    """
    m = debt + sigma * T  # demanded, not yet commanded mass [kg]
    threshold = fraction * T * jnp.maximum(sigma_max, -sigma_min)
    fire = jnp.abs(m) > threshold
    sigma_cmd = jnp.where(fire, jnp.clip(m / T, sigma_min, sigma_max), 0.0)
    return sigma_cmd, m - sigma_cmd * T


def pwm_schedule(duty, T, n_periods: int, resolution: float = 1e-6) -> DutySchedule:
    """Both exhaust valves (se, be) switched with on-time t_s = duty T (rounded to ``resolution``)
    in each of ``n_periods`` periods starting at 0 (2 n - 1 switches; IC1 trivially holds)."""
    ts = jnp.round(duty * T / resolution) * resolution
    k = jnp.arange(n_periods, dtype=float)
    offs = k * T + ts
    ons = (k[1:]) * T
    t_switch = jnp.stack([offs[:-1], ons], axis=1).reshape(-1)
    t_switch = jnp.concatenate([t_switch, offs[-1:]])
    m = 2 * n_periods - 1
    rows_on = (jnp.arange(m + 1) % 2 == 0).astype(float)
    full = ts >= T
    none = ts <= 0
    t_switch = jnp.where(full | none, PAD_TIME + jnp.arange(m, dtype=float), t_switch)
    rows_on = jnp.where(full, 1.0, jnp.where(none, 0.0, rows_on))
    values = jnp.zeros((m + 1, 4)).at[:, 2].set(rows_on).at[:, 3].set(rows_on)
    return DutySchedule(t_switch, values)


def measurement_model(U_sup, base: Params | None = None):
    """M0 for the valve measurement: a 1 m^3 chamber and a negligible piston area, at U_sup [V]."""
    from .. import make_model
    from ..params import replace

    base = default_params("m0") if base is None else base
    params = replace(base, V_d=MEASURE_V, A_pst=MEASURE_A_PST)
    params = eqx.tree_at(lambda p: p.disturbances.U_sup, params, jnp.asarray(U_sup, dtype=float))
    return make_model("m0", params=params)


def _check_periods(n_periods, n_skip) -> None:
    """The averaging window of a measurement: n_periods >= 1 PWM periods, the first n_skip dropped."""
    if isinstance(n_periods, bool) or not isinstance(n_periods, (int, np.integer)) or n_periods < 1:
        raise ValueError(f"n_periods must be an integer >= 1, got {n_periods!r}")
    if isinstance(n_skip, bool) or not isinstance(n_skip, (int, np.integer)) or not 0 <= n_skip < n_periods:
        raise ValueError(f"n_skip must be an integer in [0, n_periods - 1] = [0, {n_periods - 1}], got {n_skip!r}")


def measure_point(duty, dp, U_sup, T: float = 5e-3, n_periods: int = 3, n_skip: int = 2, base: Params | None = None,
                  config=None):  # fmt: skip
    """sigma_T/sigma_m of the small (se) and big (be) valve at one (t_s/T, Delta-p, U_sup):
    the mean flow over periods n_skip..n_periods of steady PWM, divided by the fully open flow.
    Pure (vmap it). Returns (ratio (2,), result_code)."""
    from ..solvers import SolverConfig, solve
    from .loop import Metered

    _check_periods(n_periods, n_skip)
    model = measurement_model(U_sup, base)
    p = model.params
    d = p.disturbances
    p_ch = d.p_amb + dp
    m_ch = p_ch * MEASURE_V / (p.constants.R * d.T_amb)
    y0 = jnp.concatenate([jnp.zeros(12), jnp.stack([m_ch, p_ch, 0.0, 0.0]), jnp.zeros(4)])
    sched = pwm_schedule(duty, T, n_periods)
    config = SolverConfig(rtol=1e-5, atol=1e-5, max_steps=32768) if config is None else config
    tr = solve(Metered(model), sched, y0, n_periods * T, ts=jnp.array([n_skip * T]), config=config, throw=False)
    mass = tr.y_final[16:] - tr.y[0, 16:]
    s_m = valve_max_flows(p, p_ch, d.p_sup)
    window = (n_periods - n_skip) * T
    ratio = jnp.stack([mass[2] / (window * s_m[2]), mass[3] / (window * s_m[3])])
    return ratio, tr.result_code


def measure_lut(duties=None, dps=None, U_sups=None, T: float = 5e-3, n_periods: int = 3, n_skip: int = 2,
                coarse_step: float = 0.1, batch: int = 1, progress: bool = True) -> tuple[ValveLUT, dict]:  # fmt: skip
    """The sweep of Figs. 5.10-5.11 on M0: sigma_T/sigma_m of both valve sizes on a grid of t_s/T
    (``duties``, default 0.025 steps), Delta-p and U_sup.

    Adaptive in the duty: a coarse pass (``coarse_step``) locates, for each (Delta-p, U_sup), the
    transition where either valve's ratio leaves 0 and reaches 1; only the fine duties inside it
    are simulated, the others are interpolated from the coarse pass (flat at 0 or 1 there).
    Duties 0 and 1 are 0 and 1 by definition. The final curves are made monotone (cumulative max)
    for the inverse (5.22). ``batch > 1`` vmaps that many points per call (worth it on an
    accelerator; on a CPU the per-point solves are as fast sequentially).

    Returns (lut, raw) with ``raw`` holding the measured ratios (NaN where not simulated), the
    result codes and the wall time.
    """
    import time

    from tqdm.auto import tqdm

    duties = np.round(np.arange(1, 40) * 0.025, 4) if duties is None else np.asarray(duties, float)
    dps = np.array([0.25, 1.0, 2.0, 4.0, 6.0, 8.0, 10.0]) * 1e5 if dps is None else np.asarray(dps, float)
    U_sups = np.array([16.0, 24.0, 32.0]) if U_sups is None else np.asarray(U_sups, float)
    one = eqx.filter_jit(lambda q: measure_point(q[0], q[1], q[2], T, n_periods, n_skip))
    many = eqx.filter_jit(jax.vmap(lambda q: measure_point(q[0], q[1], q[2], T, n_periods, n_skip)))

    def evaluate(pts):
        pts = np.asarray(pts, float)
        if batch <= 1:
            out = [one(jnp.asarray(q)) for q in pts]
            return np.array([np.asarray(r) for r, _ in out]), np.array([int(c) for _, c in out])
        n = len(pts)
        n_pad = int(math.ceil(n / batch)) * batch
        pp = np.vstack([pts, np.repeat(pts[-1:], n_pad - n, axis=0)])
        rs, cs = zip(*(many(jnp.asarray(pp[b : b + batch])) for b in range(0, n_pad, batch)))
        return np.concatenate([np.asarray(r) for r in rs])[:n], np.concatenate([np.asarray(c) for c in cs])[:n]

    coarse = np.round(np.arange(coarse_step, 1.0 - 1e-9, coarse_step), 4)
    raw = np.full((2, len(dps), len(U_sups), len(duties)), np.nan)
    codes = np.zeros((len(dps), len(U_sups), len(duties)), dtype=int)
    n_sim = 0
    start = time.perf_counter()
    combos = [(i, j) for i in range(len(dps)) for j in range(len(U_sups))]
    with tqdm(total=len(combos), desc="valve characteristics on M0", unit="(dp,U)", disable=not progress) as bar:
        for i, j in combos:
            rc, cc = evaluate([[d, dps[i], U_sups[j]] for d in coarse])
            n_sim += len(coarse)
            # transition: from the last coarse duty where both ratios are ~0 to the first where both are ~1
            lo_ok = np.nonzero(np.all(rc < 1e-3, axis=1))[0]
            hi_ok = np.nonzero(np.all(rc > 0.999, axis=1))[0]
            d_lo = coarse[lo_ok[-1]] if lo_ok.size else 0.0
            d_hi = coarse[hi_ok[0]] if hi_ok.size else 1.0
            full_d = np.concatenate([[0.0], coarse, [1.0]])
            for s in range(2):
                curve = np.concatenate([[0.0], rc[:, s], [1.0]])
                raw[s, i, j] = np.interp(duties, full_d, curve)
            fine = [k for k, d in enumerate(duties) if d_lo < d < d_hi]
            rf, cf = evaluate([[duties[k], dps[i], U_sups[j]] for k in fine])
            n_sim += len(fine)
            for m, k in enumerate(fine):
                raw[:, i, j, k] = rf[m]
                codes[i, j, k] = cf[m]
            for m, d in enumerate(coarse):
                k = np.nonzero(np.isclose(duties, d))[0]
                if k.size:
                    codes[i, j, k[0]] = cc[m]
            bar.update(1)
    wall = time.perf_counter() - start
    full_duty = np.concatenate([[0.0], duties, [1.0]])
    shape = (2, len(dps), len(U_sups), 1)
    table = np.concatenate([np.zeros(shape), raw, np.ones(shape)], axis=-1)
    table = np.clip(np.maximum.accumulate(table, axis=-1), 0.0, 1.0)
    lut = ValveLUT(duty=jnp.asarray(full_duty), dp=jnp.asarray(dps), U_sup=jnp.asarray(U_sups),
                   ratio=jnp.asarray(table), T=T)  # fmt: skip
    return lut, {"ratio_raw": raw, "result_code": codes, "n_periods": n_periods, "n_skip": n_skip,
                 "n_simulated": n_sim, "wall_s": wall}  # fmt: skip


def periodic_schedule(cmd: ValveCommand, T, n_periods: int) -> DutySchedule:
    """The interval command ``cmd`` repeated for ``n_periods`` periods from t = 0 (steady PWM)."""
    on = cmd.on > 0.5
    active = on & (cmd.t_off < T)
    k = jnp.arange(n_periods, dtype=float)
    offs = jnp.where(active[:, None], k[None, :] * T + cmd.t_off[:, None], PAD_TIME)  # (4, n)
    ons = jnp.where(active[:, None], k[None, 1:] * T, PAD_TIME)  # (4, n - 1)
    t_switch = jnp.sort(jnp.concatenate([offs.reshape(-1), ons.reshape(-1)]))
    left = jnp.concatenate([jnp.zeros(1), t_switch])
    phase = jnp.mod(left + 1e-9, T)
    rows = (on[None, :] & ((phase[:, None] < cmd.t_off[None, :]) | ~active[None, :])).astype(float)
    return DutySchedule(t_switch, rows)


def mean_flow_on_m0(sigma, p_ch, U_sup, lut: ValveLUT | None = None, T: float = 5e-3, n_periods: int = 3,
                    n_skip: int = 2, base: Params | None = None):  # fmt: skip
    """The mean mass flow [kg/s] that M0's valves deliver when `DynamicDecomposition` serves the
    constant demand ``sigma`` [kg/s] at chamber pressure ``p_ch`` [Pa] (held by the 1 m^3
    measurement chamber) and supply voltage ``U_sup`` [V]: steady PWM, mean over periods
    n_skip..n_periods (load flow positive, exhaust negative). Pure (vmap it)."""
    from ..solvers import SolverConfig, solve
    from .base import Measurement
    from .loop import Metered

    _check_periods(n_periods, n_skip)
    model = measurement_model(U_sup, base)
    p = model.params
    d = p.disturbances
    dyn = DynamicDecomposition(lut=load_lut() if lut is None else lut, params=default_params("m0"))
    meas = Measurement(t=jnp.zeros(()), x_pst=jnp.zeros(()), p_ch=jnp.asarray(p_ch, float), U_sup=d.U_sup, p_sup=d.p_sup)
    cmd = dyn.command(jnp.asarray(sigma, float), meas, T)
    sched = periodic_schedule(cmd, T, n_periods)
    m_ch = p_ch * MEASURE_V / (p.constants.R * d.T_amb)
    y0 = jnp.concatenate([jnp.zeros(12), jnp.stack([m_ch, jnp.asarray(p_ch, float), 0.0, 0.0]), jnp.zeros(4)])
    cfg = SolverConfig(rtol=1e-5, atol=1e-5, max_steps=32768)
    tr = solve(Metered(model), sched, y0, n_periods * T, ts=jnp.array([n_skip * T]), config=cfg, throw=False)
    mass = tr.y_final[16:] - tr.y[0, 16:]
    window = (n_periods - n_skip) * T
    return (mass[0] + mass[1] - mass[2] - mass[3]) / window, cmd, tr.result_code


def save_lut(lut: ValveLUT, path, raw: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = ("ratio_raw", "result_code", "n_periods", "n_skip", "n_simulated", "wall_s")
    extra = {} if raw is None else {k: np.asarray(raw[k]) for k in keys if k in raw}
    np.savez(path, duty=np.asarray(lut.duty), dp=np.asarray(lut.dp), U_sup=np.asarray(lut.U_sup),
             ratio=np.asarray(lut.ratio), T=np.asarray(lut.T), **extra)  # fmt: skip
    return path


def load_lut(path=None) -> ValveLUT:
    """The packaged M0 valve characteristics (``epcjax/data/valve_lut.npz``) or ``path``."""
    if path is None:
        from importlib.resources import files

        path = files("epcjax") / "data" / LUT_FILE
    with open(path, "rb") as fh:
        d = np.load(fh)
        return ValveLUT(duty=jnp.asarray(d["duty"]), dp=jnp.asarray(d["dp"]), U_sup=jnp.asarray(d["U_sup"]),
                        ratio=jnp.asarray(d["ratio"]), T=float(d["T"]))  # fmt: skip


def _main(argv=None) -> int:
    """``python -m epcjax.control.massflow [OUT]``: measure the characteristics on M0 and write
    the table (default: the package's ``epcjax/data/valve_lut.npz``)."""
    import sys

    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else Path(__file__).resolve().parents[1] / "data" / LUT_FILE
    lut, raw = measure_lut()
    save_lut(lut, out, raw)
    bad = int(np.sum(raw["result_code"] != 0))
    print(f"wrote {out} ({raw['n_simulated']} M0 solves, {bad} failed, {raw['wall_s']:.0f} s)")
    return 0 if bad == 0 else 1


if __name__ == "__main__":
    raise SystemExit(_main())

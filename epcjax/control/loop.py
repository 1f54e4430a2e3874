"""The sampled-data closed loop: controller every ``Ts``, zero-order hold, plant by diffrax.

Everything here is a pure function of pytrees (`equinox.Module`s): `step` advances one control
interval, `run` is ``jax.lax.scan`` over `step`, so a loop jits, vmaps over parameters and
references (`run_batch`) and differentiates where its controller does. `simulate` is the
host-side driver (chunks of the scan, a tqdm bar, numpy results).

One control interval [t_k, t_k + Ts) (Fig. 5.1):

1. `measure`: x_pst (+ uniform noise of ``noise`` x X100 amplitude), p_ch, U_sup, p_sup (2.69).
2. the estimator (`TrueState` or `epcjax.control.observer.HighGainObserver`) gives z = [x, v, a]
   (B.8)-(B.10) and p_ch;
3. the position controller gives sigma_v, saturated to [sigma_min(p), sigma_max(p)] (2.28);
4. the mass-flow controller (allocator) turns sigma_v into the plant input: a
   `MassFlowSchedule` for M2 (`DirectMassFlow`) or a PWM `DutySchedule` inside the interval for
   M1/M0 (`ValveCommand`: which valves open at t_k and when each closes);
5. `plant_step`: `epcjax.solve` from the previous state over the interval (the switching
   instants are jump times), saving ``n_sub`` points for the log.

The plant is wrapped in `Metered`, which appends the cumulative mass through each valve [kg]
(the air consumption R8 is the load valves' total).

The interface a later environment reuses: ``state = init_state(loop, y0, reference, key)``,
``state, log = step(loop, state, reference)``; the baseline's action without integrating,
``control(loop, state, reference)``; or, with its own action instead of the controller,
``y, fine = plant_step(loop.metered, inputs, y, t0, Ts, n_sub, config)``.
`epcjax.control.benchmark.smc_baseline` builds the M0 SMC baseline (SMC3 / SMC4) loop.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from ..characteristic import load_force_fl2
from ..inputs import PAD_TIME, DutySchedule, Input, MassFlowSchedule
from ..models import M0, M2
from ..models.base import PlantModel
from ..models.metered import METER_NAMES, Metered  # noqa: F401  (re-exported: the loop's plant wrapper)
from ..solvers import SolverConfig, solve
from .base import X100, Allocator, Command, Estimate, Estimator, Measurement, PositionController, RefSample
from .sequences import Reference



# ---------------------------------------------------------------------------------------------
# Valve commands (PWM inside one interval)
# ---------------------------------------------------------------------------------------------


class ValveCommand(eqx.Module):
    """Valve commands over one control interval of length T.

    Attributes:
        on: (4,) 1 for the valves [sl, bl, se, be] commanded open at the interval start.
        t_off: (4,) switch-off instant after the interval start [s], in [0, T]; T (or more)
            keeps the valve open to the end of the interval.
    """

    on: Float[Array, "4"]
    t_off: Float[Array, "4"]

    @classmethod
    def closed(cls) -> "ValveCommand":
        return cls(jnp.zeros(4), jnp.zeros(4))

    def duty(self, T) -> Float[Array, "4"]:
        """The effective duty cycle t_s/T of each valve [-]."""
        return self.on * jnp.clip(self.t_off / T, 0.0, 1.0)

    def ic1_ok(self) -> Array:
        """IC1: no load valve (sl, bl) and exhaust valve (se, be) commanded open together."""
        return ~((jnp.max(self.on[:2]) > 0) & (jnp.max(self.on[2:]) > 0))

    def to_schedule(self, t0, T) -> DutySchedule:
        """The interval's `DutySchedule` [md_sl, md_bl, md_se, md_be] in {0, 1} with the switch-off
        instants as jump times (4 switches, the unused ones padded far beyond the horizon)."""
        on = self.on > 0.5
        active = on & (self.t_off < T)
        tau = jnp.where(active, t0 + self.t_off, PAD_TIME + jnp.arange(4.0))
        t_switch = jnp.sort(tau)
        bounds = jnp.concatenate([jnp.array([-jnp.inf]), t_switch])  # start of each of the 5 rows
        rows = (on[None, :] & (tau[None, :] > bounds[:, None])).astype(float)
        return DutySchedule(t_switch, rows)


# ---------------------------------------------------------------------------------------------
# Estimators
# ---------------------------------------------------------------------------------------------


class TrueState(Estimator):
    """Full-state feedback: the plant's own [x_pst, v_pst, dv_pst/dt] and p_ch (no observer;
    Table 5.1's LQ/Hinf/SMC/SMC1-3)."""

    def init(self, meas: Measurement, Ts) -> Array:
        return jnp.zeros(0)

    def __call__(self, state, meas: Measurement, truth: Estimate, Ts):
        return truth, state


# ---------------------------------------------------------------------------------------------
# Allocators for M2
# ---------------------------------------------------------------------------------------------


class DirectMassFlow(Allocator):
    """M2: the saturated sigma_v is the plant input, held over the interval."""

    def __call__(self, sigma, meas: Measurement, t0, Ts):
        return MassFlowSchedule.constant(sigma), ValveCommand.closed()


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------


def _index(model: PlantModel, name: str) -> int:
    return model.state_names.index(name)


def measure(plant: PlantModel, y, t, noise, key) -> Measurement:
    """(2.69)-(2.71): x_pst with uniform noise of amplitude ``noise`` X100, p_ch, U_sup, p_sup."""
    d = plant.params.disturbances
    x = y[_index(plant, "x_pst")]
    n = noise * X100 * jax.random.uniform(key, (), minval=-1.0, maxval=1.0)
    return Measurement(t=t, x_pst=x + n, p_ch=y[_index(plant, "p_ch")], U_sup=d.U_sup, p_sup=d.p_sup)


def true_estimate(plant: PlantModel, y, t) -> Estimate:
    """The plant's [x_pst, v_pst, a_pst = dv_pst/dt] and p_ch (a_pst does not depend on u)."""
    u0 = jnp.zeros(4) if plant.input_kind == "duty" else jnp.zeros(())
    dy = plant.vector_field(t, y, u0)
    iv = _index(plant, "v_pst")
    return Estimate(x=y[_index(plant, "x_pst")], v=y[iv], a=dy[iv], p_ch=y[_index(plant, "p_ch")])


def rest_state(plant: PlantModel, x_pst) -> Array:
    """A rest state at stroke ``x_pst`` [m]: v = 0, p_ch = p_amb + Fl2(x)/A_pst (no friction
    load), valves closed; M0's m_ch from T_ch = T_amb (2.25)."""
    p = plant.params
    d = p.disturbances
    fl2 = load_force_fl2(p.load, p.piston.c_hsp, p.piston.x_hsp0, x_pst)
    p_ch = d.p_amb + fl2 / p.piston.A_pst
    if isinstance(plant, M0):
        V = p.chamber.V_d + p.piston.A_pst * x_pst
        m_ch = p_ch * V / (p.constants.R * d.T_amb)
        return jnp.concatenate([jnp.zeros(12), jnp.stack([m_ch, p_ch, jnp.zeros_like(p_ch), jnp.asarray(x_pst, float)])])
    return jnp.stack([p_ch, jnp.zeros_like(p_ch), jnp.asarray(x_pst, float)])


def plant_step(plant: Metered, inputs: Input, y, t0, Ts, n_sub: int, config: SolverConfig):
    """Integrate the metered plant over [t0, t0 + Ts] under ``inputs``.

    Returns ``(y_next, fine)`` with ``fine`` = dict(t (n_sub,), y (n_sub, n), result_code,
    num_steps): the states at t0 + i Ts / n_sub, i = 0..n_sub-1.
    """
    ts = t0 + Ts * jnp.arange(n_sub) / n_sub
    tr = solve(plant, inputs, y, t0 + Ts, t0=t0, ts=ts, config=config, throw=False)
    return tr.y_final, dict(t=ts, y=tr.y, result_code=tr.result_code, num_steps=tr.num_steps)


def default_config(plant: PlantModel) -> SolverConfig:
    """The default Rodas5P for the stiff M0/M1, Tsit5 for M2 (non-stiff: eigenvalues ~ 300 rad/s)."""
    if isinstance(plant, M2):
        return SolverConfig(solver="tsit5", rtol=1e-8, atol=1e-8, dt0=1e-4, max_steps=512)
    return SolverConfig(rtol=1e-6, atol=1e-6, dt0=1e-6, max_steps=16384)


class ClosedLoop(eqx.Module):
    """Plant + estimator + position controller + mass-flow allocator, sampled every ``Ts``.

    Attributes:
        plant: M0, M1 or M2 (smooth mode; the hard hybrid solver is host-side).
        controller: a position controller (`LQServo`, `HInfController`, `SlidingMode`).
        allocator: `DirectMassFlow` (M2) or `StaticDecomposition` / `DynamicDecomposition`
            (M1, M0).
        estimator: `TrueState` or `HighGainObserver`.
        Ts: sample time [s] (5 ms; 1 ms for SMC2).
        noise: measurement noise amplitude on x_pst, fraction of X100 (0.02 = 2 %).
        n_sub: saved points per interval (static).
        config: the plant's `SolverConfig`.
    """

    plant: PlantModel
    controller: PositionController
    allocator: Allocator
    estimator: Estimator = eqx.field(default_factory=TrueState)
    Ts: Float[Array, ""] = eqx.field(converter=lambda v: jnp.asarray(v, dtype=float), default=5e-3)
    noise: Float[Array, ""] = eqx.field(converter=lambda v: jnp.asarray(v, dtype=float), default=0.0)
    n_sub: int = eqx.field(static=True, default=10)
    config: SolverConfig | None = None

    def __check_init__(self):
        from ..validation import is_concrete

        if self.plant.smoothing.hard:
            raise ValueError("the closed loop needs a smooth plant (the hard M0 solver is host-side); "
                             "got smoothing='hard'")  # fmt: skip
        if is_concrete(self.Ts):
            ts = np.asarray(self.Ts)
            if not np.all((ts >= 1e-4) & (ts <= 0.1)):
                raise ValueError(f"ClosedLoop.Ts must lie in [1e-4, 0.1] s, got {ts}")
        if is_concrete(self.noise) and not np.all((np.asarray(self.noise) >= 0) & (np.asarray(self.noise) <= 0.5)):
            raise ValueError(f"ClosedLoop.noise must lie in [0, 0.5] (fraction of X100), got {np.asarray(self.noise)}")
        if self.n_sub < 1:
            raise ValueError(f"ClosedLoop.n_sub must be >= 1, got {self.n_sub}")
        est_ts = getattr(self.estimator, "Ts", None)
        if est_ts is not None and is_concrete(est_ts) and is_concrete(self.Ts):
            # the observer's Phi/Gam/Lam are discretised at its design Ts: another loop Ts is wrong
            e, ts = np.asarray(est_ts, dtype=float), np.asarray(self.Ts, dtype=float)
            if not np.all(np.isclose(e, ts, rtol=1e-9, atol=0.0)):
                raise ValueError(f"the estimator {type(self.estimator).__name__} was designed for Ts = {e} s, "
                                 f"but ClosedLoop.Ts = {ts} s; design it at the loop's Ts "
                                 f"(e.g. HighGainObserver.design(Ts={ts}))")  # fmt: skip
        if isinstance(self.allocator, DirectMassFlow) and self.plant.input_kind != "mass_flow":
            raise ValueError(f"DirectMassFlow drives M2 only; {self.plant.name.upper()} needs a valve "
                             "decomposition (StaticDecomposition or DynamicDecomposition)")  # fmt: skip

    @property
    def metered(self) -> Metered:
        return Metered(self.plant)

    @property
    def solver_config(self) -> SolverConfig:
        return default_config(self.plant) if self.config is None else self.config


class LoopState(eqx.Module):
    """Carry of the scan: interval counter k (t_k = t0 + k Ts), plant state (metered), controller
    and estimator states, PRNG key."""

    k: Array
    t0: Array
    y: Array
    ctrl: Any
    est: Any
    key: PRNGKeyArray


def loop_time(loop: ClosedLoop, state: LoopState) -> Array:
    """t_k = t0 + k Ts [s]."""
    return state.t0 + state.k * loop.Ts


def init_state(loop: ClosedLoop, y0, reference: Reference, key=None, t0: float = 0.0) -> LoopState:
    """Initial carry: plant at ``y0`` (unmetered state, meters start at 0), controller and
    estimator initialised from the first measurement and reference sample."""
    key = jax.random.PRNGKey(0) if key is None else key
    y0 = jnp.asarray(y0, dtype=float)
    y = jnp.concatenate([y0, jnp.zeros(4)])
    t0 = jnp.asarray(t0, dtype=float)
    key, sub = jax.random.split(key)
    meas = measure(loop.plant, y0, t0, loop.noise, sub)
    est_state = loop.estimator.init(meas, loop.Ts)
    truth = true_estimate(loop.plant, y0, t0)
    est, _ = loop.estimator(est_state, meas, truth, loop.Ts)
    ctrl_state = loop.controller.init(est, reference(t0))
    return LoopState(k=jnp.asarray(0, dtype=jnp.int32), t0=t0, y=y, ctrl=ctrl_state, est=est_state, key=key)


def control(loop: ClosedLoop, state: LoopState, reference: Reference) -> dict:
    """The controller side of one interval at t_k, without integrating the plant. Pure.

    Returns dict(inputs (the plant `Input` for [t_k, t_k + Ts)), valves (`ValveCommand`), cmd
    (`Command`: sigma_v, limits, s), meas, est, truth, ref, ctrl / est_state (the controller's and
    estimator's next states), key). An environment uses it to get the baseline's action for
    the current state, e.g. ``control(loop, state, ref)["valves"].duty(loop.Ts)``.
    """
    plant = loop.plant
    t = loop_time(loop, state)
    yp = state.y[: plant.n_states]
    key, k_noise = jax.random.split(state.key)
    meas = measure(plant, yp, t, loop.noise, k_noise)
    truth = true_estimate(plant, yp, t)
    est, est_state = loop.estimator(state.est, meas, truth, loop.Ts)
    ref = reference(t)
    cmd, ctrl_state = loop.controller(state.ctrl, est, ref, meas, loop.Ts)
    inputs, valves = loop.allocator(cmd.sigma, meas, t, loop.Ts)
    return dict(inputs=inputs, valves=valves, cmd=cmd, meas=meas, est=est, truth=truth, ref=ref, ctrl=ctrl_state,
                est_state=est_state, key=key)  # fmt: skip


def step(loop: ClosedLoop, state: LoopState, reference: Reference):
    """One control interval: measure, estimate, control, allocate, integrate. Pure.

    Returns ``(state_next, log)``; ``log`` holds per-interval scalars (t, x_ref, measured x,
    estimate, true state, sigma_raw/sigma/limits, valve command) and the ``n_sub`` saved plant
    states of the interval (``y_fine``).
    """
    t = loop_time(loop, state)
    d = control(loop, state, reference)
    meas, est, truth, ref, cmd, valves = d["meas"], d["est"], d["truth"], d["ref"], d["cmd"], d["valves"]
    inputs, ctrl_state, est_state, key = d["inputs"], d["ctrl"], d["est_state"], d["key"]
    y_next, fine = plant_step(loop.metered, inputs, state.y, t, loop.Ts, loop.n_sub, loop.solver_config)
    log = dict(
        t=t, x_ref=ref.r, x_meas=meas.x_pst, est=est.z, true=truth.z, p_meas=meas.p_ch,
        sigma_raw=cmd.sigma_raw, sigma=cmd.sigma, sigma_min=cmd.sigma_min, sigma_max=cmd.sigma_max,
        s=cmd.s, on=valves.on, t_off=valves.t_off, t_fine=fine["t"], y_fine=fine["y"],
        result_code=fine["result_code"], num_steps=fine["num_steps"],
    )  # fmt: skip
    new = LoopState(k=state.k + 1, t0=state.t0, y=y_next, ctrl=ctrl_state, est=est_state, key=key)
    return new, log


def _run(loop: ClosedLoop, state: LoopState, reference: Reference, n_steps: int):
    return jax.lax.scan(lambda s, _: step(loop, s, reference), state, None, length=n_steps)


@eqx.filter_jit
def run(loop: ClosedLoop, state: LoopState, reference: Reference, n_steps: int):
    """``(state_final, logs) = run(loop, state, reference, n_steps)``: ``n_steps`` intervals
    (``jax.lax.scan`` over `step`), jitted; ``n_steps`` is static."""
    return _run(loop, state, reference, n_steps)


@eqx.filter_jit
def run_batch(make_loop, thetas, states: LoopState, reference: Reference, n_steps: int):
    """vmap of `run` over a batch: ``make_loop(theta) -> ClosedLoop`` for each leading-axis slice
    of ``thetas`` (e.g. perturbed plant parameters), with batched ``states``."""
    return jax.vmap(lambda th, st: _run(make_loop(th), st, reference, n_steps))(thetas, states)


def _n_intervals(t1, Ts) -> int:
    """The number of sample intervals in ``[0, t1]``: ``t1`` must be > 0 and a multiple of ``Ts``."""
    t1, Ts = float(t1), float(Ts)
    if not (math.isfinite(t1) and t1 > 0):
        raise ValueError(f"t1 must be a finite horizon > 0 s, got t1 = {t1!r} (Ts = {Ts} s)")
    n = int(round(t1 / Ts))
    if n < 1 or not math.isclose(n * Ts, t1, rel_tol=0, abs_tol=1e-9):
        raise ValueError(f"the horizon t1 = {t1} s must be a positive multiple of Ts = {Ts} s")
    return n


def _check_max_chunk(max_chunk) -> int:
    if isinstance(max_chunk, bool) or not isinstance(max_chunk, (int, np.integer)) or max_chunk < 1:
        raise ValueError(f"max_chunk must be an integer >= 1, got {max_chunk!r}")
    return int(max_chunk)


def _chunk_size(n: int, max_chunk: int) -> int:
    for c in range(min(n, max_chunk), 0, -1):
        if n % c == 0:
            return c
    return 1


class LoopResult(eqx.Module):
    """Host-side result of `simulate`: numpy columns on the fine grid and per interval."""

    columns: dict  # fine grid: t, x_ref, x_pst, v_pst, p_ch, sigma_v, sigma_min, sigma_max, md_*
    intervals: dict  # per interval: t, x_ref, x_meas, est, true, sigma_raw, sigma, on, t_off, ...
    Ts: float = eqx.field(static=True)
    wall_s: float = eqx.field(static=True)
    n_failed: int = eqx.field(static=True)
    total_steps: int = eqx.field(static=True)
    first_chunk_s: float = eqx.field(static=True, default=float("nan"))  # incl. compilation
    run_s: float = eqx.field(static=True, default=float("nan"))  # wall time without compilation (est.)


def _assemble(loop: ClosedLoop, reference: Reference, logs: dict, wall: float) -> LoopResult:
    plant = loop.plant
    Ts = float(loop.Ts)
    iv = {k: np.asarray(v) for k, v in logs.items() if k not in ("t_fine", "y_fine")}
    t_f = np.asarray(logs["t_fine"]).reshape(-1)
    y_f = np.asarray(logs["y_fine"]).reshape(-1, plant.n_states + 4)
    names = Metered(plant).state_names
    n_sub = loop.n_sub
    rep = lambda a: np.repeat(np.asarray(a), n_sub, axis=0)  # noqa: E731 (ZOH onto the fine grid)
    cols = {"t": t_f, "x_ref": np.asarray(reference.value(t_f))}
    for q in ("x_pst", "v_pst", "p_ch") + METER_NAMES:
        cols[q] = y_f[:, names.index(q)]
    if "m_ch" in names:
        cols["m_ch"] = y_f[:, names.index("m_ch")]
    for q in ("sigma", "sigma_raw", "sigma_min", "sigma_max"):
        cols["sigma_v" if q == "sigma" else q] = rep(iv[q])
    t_in = t_f - rep(iv["t"])
    on, t_off = rep(iv["on"]), rep(iv["t_off"])
    for j, name in enumerate(("sl", "bl", "se", "be")):
        cols[f"md_{name}"] = ((on[:, j] > 0.5) & (t_in < t_off[:, j] - 1e-12)).astype(float)
    fails = int(np.sum(iv["result_code"] != 0))
    return LoopResult(columns=cols, intervals=iv, Ts=Ts, wall_s=wall, n_failed=fails,
                      total_steps=int(np.sum(iv["num_steps"])))  # fmt: skip


def simulate(loop: ClosedLoop, reference: Reference, y0=None, *, t1: float | None = None, key=None,
             max_chunk: int = 200, progress: bool = True, desc: str = "") -> LoopResult:  # fmt: skip
    """Run the loop over ``reference`` (from rest at its initial stroke unless ``y0``) to ``t1``
    (default: the reference's horizon), in jitted chunks of the scan with a tqdm bar.

    Returns a `LoopResult`; ``n_failed`` counts intervals whose solve did not succeed.
    """
    import time

    from tqdm.auto import tqdm

    max_chunk = _check_max_chunk(max_chunk)
    t1 = float(reference.horizon) if t1 is None else t1
    n_total = _n_intervals(t1, loop.Ts)
    y0 = rest_state(loop.plant, reference.initial_stroke()) if y0 is None else jnp.asarray(y0, float)
    state = init_state(loop, y0, reference, key)
    chunk = _chunk_size(n_total, max_chunk)
    parts = []
    start = time.perf_counter()
    first = None
    with tqdm(total=n_total, desc=desc or f"{loop.plant.name.upper()} loop", unit="Ts", disable=not progress,
              leave=False) as bar:  # fmt: skip
        for i in range(n_total // chunk):
            state, logs = run(loop, state, reference, chunk)
            parts.append(jax.tree_util.tree_map(np.asarray, logs))
            if i == 0:
                first = time.perf_counter() - start
            bar.update(chunk)
    wall = time.perf_counter() - start
    logs = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    res = _assemble(loop, reference, logs, wall)
    # the first chunk includes the compilation: estimate the run time from the later chunks
    n_chunks = n_total // chunk
    run_s = (wall - first) * n_chunks / (n_chunks - 1) if n_chunks > 1 else float("nan")
    return LoopResult(
        columns=res.columns, intervals=res.intervals, Ts=res.Ts, wall_s=wall, n_failed=res.n_failed,
        total_steps=res.total_steps, first_chunk_s=first, run_s=run_s)


def batch_simulate(make_loop, thetas, reference: Reference, *, t1: float | None = None, key=None,
                   max_chunk: int = 200, progress: bool = True, desc: str = "batch") -> list[LoopResult]:  # fmt: skip
    """`simulate` for a batch: ``make_loop(theta)`` for each leading-axis slice of the pytree
    ``thetas`` (vmapped, one compiled loop), each from rest at the reference's initial stroke.
    Returns one `LoopResult` per member (``wall_s`` is the batch's wall time)."""
    import time

    from tqdm.auto import tqdm

    max_chunk = _check_max_chunk(max_chunk)
    n_batch = jax.tree_util.tree_leaves(thetas)[0].shape[0]
    loop0 = make_loop(jax.tree_util.tree_map(lambda a: a[0], thetas))
    t1 = float(reference.horizon) if t1 is None else t1
    n_total = _n_intervals(t1, loop0.Ts)
    key = jax.random.PRNGKey(0) if key is None else key
    keys = jax.random.split(key, n_batch)

    @eqx.filter_jit
    def _init(th, k):
        lp = make_loop(th)
        return init_state(lp, rest_state(lp.plant, reference.initial_stroke()), reference, k)

    states = jax.vmap(_init)(thetas, keys)
    chunk = _chunk_size(n_total, max_chunk)
    parts = []
    start = time.perf_counter()
    with tqdm(total=n_total, desc=desc, unit="Ts", disable=not progress, leave=False) as bar:
        for _ in range(n_total // chunk):
            states, logs = run_batch(make_loop, thetas, states, reference, chunk)
            parts.append(jax.tree_util.tree_map(np.asarray, logs))
            bar.update(chunk)
    wall = time.perf_counter() - start
    out = []
    for b in range(n_batch):
        logs = {k: np.concatenate([p[k][b] for p in parts]) for k in parts[0]}
        loop_b = make_loop(jax.tree_util.tree_map(lambda a: a[b], thetas))
        out.append(_assemble(loop_b, reference, logs, wall))
    return out

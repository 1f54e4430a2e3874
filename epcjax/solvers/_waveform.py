"""Waveform relaxation over one PWM interval of a valve/chamber plant (M0): the valve blocks
integrated apart from the chamber/piston block, each with its own steps.

    y1, fine = split_interval(model, on, t_off, y0, Ts, config=SolverConfig(rtol=1e-4, atol=1e-4))

Why: over a 5 ms control interval of random PWM the monolithic solve of M0 (16 states, or 20
with the env's valve-mass meters) takes ~76 Rodas5P steps, nearly all of them to resolve the
valve transients (current rise, armature flight, contact impacts at the stroke stop and the
seat); every one of those steps evaluates and factorises the whole 16-20-state system, and
under vmap every lane waits for the one with the most switches (bench/m0_env_bound.py). But M0
is four 3-state valve blocks coupled to the 4-state chamber/piston block only weakly: through
the chamber pressure p_ch in a closed valve's pressure force (2.39) one way, and through the
strokes x_j in the flow areas (Table 2.4) the other. This module integrates the interval by
block Jacobi waveform relaxation:

1. the four valve blocks (i, v, x), vmapped, each with its own adaptive Rosenbrock steps, its
   PWM switch-off as a jump time (steps land on it) and p_ch(t) from the previous sweep (the
   first sweep holds p_ch at its start value); states saved on a uniform grid of
   `grid_intervals` (n_sub, grid) + 1 points (65 for the env's n_sub = 1, 66 for n_sub = 5);
2. the chamber/piston block (m_ch, p_ch, v_pst, x_pst, plus the four meters when asked for)
   with the flow areas A_j(x_j(t)) from the C1 cubic Hermite interpolant of the saved strokes
   (values x_j, slopes v_j = dx_j/dt, both states of the valve block);
3. ``sweeps`` > 1 repeats 1-2 with p_ch(t) from the previous chamber solve.

At the env's tolerance one sweep is both more accurate in x_pst than the monolithic solve (the
block error norms do not dilute the valve and chamber errors) and several times faster under
vmap; a second sweep buys nothing measurable. Figures: bench/split_scheme.py,
docs/performance.md "The split scheme in the env".

Why hand-written: the waveform relaxation over blocks with their own step sizes is not in
diffrax (its multi-term solvers share one step sequence); the blocks' steps are the fused
Rosenbrock loop's, with the configured solver object.

Under `jax.vmap` over a batch, ``queue=`` replaces the vmapped while loops of the blocks (each
running until the batch's slowest block is done) by two work queues, one for the valve blocks of
the whole batch and one for its chamber blocks (`_fused.integrate_queue`, through
`jax.custom_batching.custom_vmap`): every block takes the steps it takes alone, and no lane waits.

Any `epcjax.models.ValveChamberPlant` can be split this way; the plant declares its block rates.

Differentiable like `epcjax.solve`: ``config.adjoint="forward"`` runs the blocks' loops for
forward-mode AD, the default ``"recursive"`` the checkpointed loops for reverse mode (the step
sizes are not differentiated). The queues are not reverse-mode differentiable.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..models.base import Sparsity, ValveChamberPlant
from . import _fused
from ._config import ROSENBROCK, SolverConfig
from ._results import from_code

GRID = 64  # default grid intervals per interval for the valve strokes (docs/performance.md)


def _chamber_sparsity(n_chamber: int, n_meters: int) -> Sparsity:
    # no rate depends on a meter: the meter columns are zero and share colour 0 with the first state
    n = n_chamber + n_meters
    pattern = np.zeros((n, n), dtype=bool)
    pattern[:, :n_chamber] = True
    return Sparsity(pattern, np.concatenate([np.arange(n_chamber), np.zeros(n_meters, int)]))


def grid_intervals(n_sub: int, grid: int = GRID) -> int:
    """The number of grid intervals: the smallest multiple of ``n_sub`` that is >= ``grid`` (so
    that the fine samples t0 + i Ts / n_sub are grid points)."""
    return n_sub * -(-grid // n_sub)


def hermite(t, tg, X, V):
    """C1 cubic Hermite interpolant at ``t`` of values X (G+1, ...) with slopes V on the uniform
    grid ``tg`` (G+1,)."""
    h = tg[1] - tg[0]
    k = jnp.clip(jnp.floor((t - tg[0]) / h).astype(jnp.int32), 0, tg.shape[0] - 2)
    s = (t - tg[k]) / h
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * X[k] + h10 * h * V[k] + h01 * X[k + 1] + h11 * h * V[k + 1]


def split_interval(
    model: ValveChamberPlant,
    on: Float[Array, " n_valves"],
    t_off: Float[Array, " n_valves"],
    y0: Float[Array, " n"],
    Ts,
    *,
    config: SolverConfig,
    n_sub: int = 1,
    meters: bool = False,
    grid: int = GRID,
    sweeps: int = 1,
    queue: float | None = None,
) -> tuple[Float[Array, " n"], dict]:
    """Integrate a valve/chamber plant over one PWM interval [0, Ts] by waveform relaxation
    (module docstring).

    Args:
        model: a `ValveChamberPlant` (M0).
        on: (n_valves,) 1 for the valves ([sl, bl, se, be] on M0) switched on at the interval
            start, else 0.
        t_off: (n_valves,) their switch-off instants after the interval start [s]; >= Ts keeps
            a valve on to the end (as `epcjax.control.loop.ValveCommand`).
        y0: the plant's states (M0: 16, (2.46)), followed by one valve-mass meter per valve [kg]
            if ``meters``.
        Ts: the interval length [s].
        config: a `SolverConfig` with a Rosenbrock solver (`Rodas5P`, `Rodas4`, `ROS34PW2`);
            rtol, atol (scaled by the plant's state scale), dt0 and max_steps apply to every block.
        n_sub: also return the states at i Ts / n_sub, i = 0..n_sub-1 (static).
        meters: y0 carries the meters (the mass through each valve since they were zeroed),
            integrated in the chamber block (static).
        grid: at least this many grid intervals for the strokes (static; `grid_intervals`).
        sweeps: waveform-relaxation sweeps (static, >= 1).
        queue: ``None`` (default), or under `jax.vmap` over B lanes: the B n_valves valve blocks
            run on one work queue of ceil(``queue`` B) lanes and the B chamber blocks on one of
            ceil(``queue`` B / n_valves) lanes (at least 16 each: narrower queues lose on the
            CPU; the chamber queue at most 64 on the CPU, where wider ones run slower; a queue
            with a lane per block is the vmapped loop), each lane taking the next
            block as soon as its own is done, instead of vmapped loops that all run until the
            slowest lane is done (each block takes the same steps; results equal to rounding).
            Forward only: not reverse-mode differentiable. Called without vmap: the default
            path (static).

    Returns:
        ``(y1, fine)``: the state at Ts and dict(y (n_sub, n), result (a `RESULTS` item: success,
        else the first block failure's), result_code (its integer), num_steps (the chamber block's steps plus the
        most any valve block took in the last sweep), valve_steps (4,), chamber_steps).
    """
    if not isinstance(model, ValveChamberPlant):
        raise TypeError(f"split_interval splits a ValveChamberPlant's valve blocks off (M0); got a {type(model).__name__}")
    if not config.is_rosenbrock:
        raise ValueError(f"split_interval needs a Rosenbrock solver {sorted(ROSENBROCK)}, got {config.solver_name!r}")
    if config.fixed_steps:
        raise ValueError(f"split_interval is adaptive; got SolverConfig.fixed_steps={config.fixed_steps}")
    if config.adjoint == "direct":
        raise ValueError("split_interval runs the Rosenbrock loops: SolverConfig.adjoint must be 'recursive' (reverse "
                         "mode, the default) or 'forward', got 'direct'")
    if grid < 1:
        raise ValueError(f"grid must be >= 1 grid interval, got {grid}")
    if sweeps < 1:
        raise ValueError(f"sweeps must be >= 1, got {sweeps}")
    if n_sub < 1:
        raise ValueError(f"n_sub must be >= 1, got {n_sub}")
    check_queue(queue, per="batch lane")
    model = model.for_fast_loop()
    nv_, n = model.n_valves, model.n_states
    n_m = nv_ if meters else 0
    y0 = jnp.asarray(y0, float)
    if y0.shape != (n + n_m,):
        raise ValueError(f"y0 must have shape ({n + n_m},) ({model.name.upper()}{f' + {n_m} meters' if meters else ''}), "
                         f"got {y0.shape}")  # fmt: skip
    spec = interval_spec(config, n_sub, meters, grid, sweeps, queue)
    args = (jnp.asarray(on, float), jnp.asarray(t_off, float), y0, jnp.asarray(Ts, float))
    if queue is None:
        out = _lane(spec, model, *args)
    else:
        dyn, static = eqx.partition(model, eqx.is_array)
        out = _queued(spec, static)(dyn, *args)
    y1, fine_y, result, nc, nv = out
    return y1, dict(y=fine_y, result=from_code(result), result_code=result, num_steps=nc + jnp.max(nv, axis=-1),
                    valve_steps=nv, chamber_steps=nc)  # fmt: skip


def check_queue(queue, per: str) -> None:
    """Raise ValueError unless ``queue`` (`split_interval`'s) is None or a finite number > 0 (not
    a bool); ``per`` names what one unit of it is per (the message)."""
    number = isinstance(queue, (int, float, np.integer, np.floating)) and not isinstance(queue, bool)
    if queue is not None and not (number and 0 < queue < np.inf):
        raise ValueError(f"queue must be None or a number of lanes per {per} > 0, got {queue!r}")


class _Spec(NamedTuple):
    """The static settings of a split interval."""

    G: int
    n_sub: int
    meters: bool
    sweeps: int
    opts: dict
    checkpoints: int | None
    queue: float | None


def interval_spec(config: SolverConfig, n_sub: int, meters: bool, grid: int, sweeps: int,
                  queue: float | None) -> _Spec:
    """`split_interval`'s static settings (its arguments, checked)."""
    kind = "lax" if config.adjoint == "forward" else "checkpointed"
    opts = dict(rtol=config.rtol, atol=config.atol, dt0=config.dt0, pcoeff=config.pcoeff, icoeff=config.icoeff,
                max_steps=config.max_steps, kind=kind, solver=config.solver, control=config.step_control)  # fmt: skip
    return _Spec(G=grid_intervals(n_sub, grid), n_sub=n_sub, meters=meters, sweeps=sweeps, opts=opts,
                 checkpoints=config.checkpoints, queue=queue)  # fmt: skip


def _scales(model: ValveChamberPlant, meters: bool):
    """(valve block scales (n_valves, 3), chamber block scales (n_chamber + meters,))."""
    nv_ = model.n_valves
    scale = np.asarray(model.state_scale, dtype=float)
    vscale = jnp.asarray(scale[: 3 * nv_].reshape(nv_, 3))
    cscale = np.concatenate([scale[3 * nv_ :], np.full(nv_ if meters else 0, 1e-4)])  # meters as `Metered`
    return vscale, jnp.asarray(cscale)


def _sweeps(spec: _Spec, model: ValveChamberPlant, y0, solve_valves, solve_chamber):
    """The waveform-relaxation sweeps (module docstring, steps 1-3) and the assembled outputs, for one
    lane (y0 (n,)) or a batch (y0 (B, n)): ``solve_valves(p_ch, held)`` and
    ``solve_chamber(ys_v, valve_steps)`` solve the blocks. Returns (y1, fine y, result code,
    chamber steps, valve steps)."""
    nvs = 3 * model.n_valves
    ip = model.chamber_pressure_index
    p_ch = jnp.broadcast_to(y0[..., nvs + ip, None], y0.shape[:-1] + (spec.G + 1,))
    codes = []
    for sweep in range(spec.sweeps):
        ys_v, zv, nv, cv = solve_valves(p_ch, sweep == 0)  # (..., n_valves, G+1, 3), (..., n_valves, 3), ...
        ys_c, zc, nc, cc = solve_chamber(ys_v, nv)  # (..., G+1, n_c), (..., n_c), ...
        p_ch = ys_c[..., ip]
        codes += [cv, cc[..., None]]
    code = jnp.concatenate(codes, axis=-1)
    bad = code != _fused.SUCCESS
    first_bad = jnp.argmax(bad, axis=-1)
    result = jnp.where(jnp.any(bad, axis=-1), jnp.take_along_axis(code, first_bad[..., None], axis=-1)[..., 0],
                       _fused.SUCCESS).astype(jnp.int32)  # fmt: skip
    lead = y0.shape[:-1]
    y1 = jnp.concatenate([zv.reshape(lead + (nvs,)), zc], axis=-1)
    every = spec.G // spec.n_sub
    fv = jnp.moveaxis(ys_v[..., ::every, :][..., : spec.n_sub, :], -2, -3)  # (..., n_sub, n_valves, 3)
    fine = jnp.concatenate([fv.reshape(lead + (spec.n_sub, nvs)), ys_c[..., ::every, :][..., : spec.n_sub, :]], axis=-1)
    return y1, fine, result, nc, nv


def _lane(spec: _Spec, model: ValveChamberPlant, on, t_off, y0, Ts):
    """One lane: the valve blocks vmapped, each block a while loop (`_fused.integrate`); under an
    outer vmap every loop runs until the batch's slowest lane is done. Reverse-mode differentiable."""
    nv_ = model.n_valves
    vscale, cscale = _scales(model, spec.meters)
    tg = Ts * jnp.arange(spec.G + 1) / spec.G
    opts = dict(spec.opts, checkpoints=spec.checkpoints)
    on = on > 0.5
    switches = on & (t_off < Ts)

    def solve_valves(p_ch, held):
        def one(k, z0, vs):
            return _valve_solve(model, k, z0, vs, on[k], t_off[k], switches[k], p_ch, held, tg, opts)

        return jax.vmap(one)(jnp.arange(nv_), y0[: 3 * nv_].reshape(nv_, 3), vscale)

    def solve_chamber(ys_v, valve_steps):
        return _chamber_solve(model, y0[3 * nv_ :], cscale, ys_v[:, :, 2].T, ys_v[:, :, 1].T, tg, spec.meters, opts)

    return _sweeps(spec, model, y0, solve_valves, solve_chamber)


def _queued(spec: _Spec, static):
    """`_lane` of the model ``eqx.combine(dyn, static)`` as a `jax.custom_batching.custom_vmap`:
    called alone it is `_lane`; under vmap it is `_batch` (the queues)."""

    @jax.custom_batching.custom_vmap
    def split(dyn, on, t_off, y0, Ts):
        return _lane(spec, eqx.combine(dyn, static), on, t_off, y0, Ts)

    @split.def_vmap
    def rule(B, in_batched, dyn, on, t_off, y0, Ts):
        b_dyn, b_on, b_off, b_y0, b_ts = in_batched
        on, t_off, y0, Ts = (a if b else jnp.broadcast_to(a, (B,) + a.shape)
                             for a, b in zip((on, t_off, y0, Ts), (b_on, b_off, b_y0, b_ts)))  # fmt: skip

        def model_of(lane):
            leaves = jax.tree_util.tree_map(lambda a, b: a[lane] if b else a, dyn, b_dyn)
            return eqx.combine(leaves, static)

        out = _batch(spec, model_of, on, t_off, y0, Ts)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return split


# A queue narrower than this many lanes loses to the vmapped loops on the CPU (its per-iteration
# overhead dominates): the split interval side by side at 3 envs without the floor 0.5-0.9x; with it,
# 0.9-1.4x at 16 envs, 1.4-1.7x at 64, 2.2x at 256.
MIN_QUEUE_LANES = 16


# The chamber queue runs slower per block step above this many lanes on the CPU (the lanes' block
# states and stroke tables outgrow the cache): its queue alone at 1024 envs 1.4-1.6x faster on 64
# lanes than on 256, at 256 envs 64 lanes as fast as 16-48 and 1.5x faster than 96 (docs/performance.md)
MAX_CHAMBER_LANES_CPU = 64


def _lanes(wanted: float, cap: int | None = None) -> int:
    """A queue's lanes: ceil(``wanted``), at least `MIN_QUEUE_LANES`, at most ``cap`` (if given and
    on the CPU) (`_fused.integrate_queue` runs the plain vmapped loop once that is every block)."""
    lanes = max(math.ceil(wanted), MIN_QUEUE_LANES)
    if cap is not None and jax.default_backend() == "cpu":
        lanes = min(lanes, max(cap, MIN_QUEUE_LANES))
    return lanes


def _batch(spec: _Spec, model_of, on, t_off, y0, Ts):
    """A batch of B lanes (leading axes B; ``model_of(lane)`` the lane's model): the B n_valves valve
    blocks on one queue of ceil(``spec.queue`` B) lanes, then the B chamber blocks on one of
    ceil(``spec.queue`` B / n_valves) lanes (at most `MAX_CHAMBER_LANES_CPU` on the CPU), each at least
    `MIN_QUEUE_LANES` (`_fused.integrate_queue`). Each block takes the steps it takes under `_lane`. Forward only
    (no reverse-mode AD)."""
    m0 = model_of(0)
    tgs = Ts[:, None] * jnp.arange(spec.G + 1) / spec.G  # (B, G+1)
    return _sweeps(spec, m0, y0, lambda p_ch, held: valve_queue(spec, model_of, on, t_off, y0, Ts, tgs, p_ch, held),
                   lambda ys_v, valve_steps: chamber_queue(spec, model_of, y0, tgs, ys_v, valve_steps))  # fmt: skip


def valve_queue(spec: _Spec, model_of, on, t_off, y0, Ts, tgs, p_ch, held: bool):
    """Step 1 of the module docstring for a batch (`_batch`'s arguments, ``tgs`` (B, G+1) the grids,
    ``p_ch`` (B, G+1) [Pa]): the valve blocks on their queue, the valves switched on first, those at
    rest last. Returns ys (B, n_valves, G+1, 3), final states, steps, codes."""
    m0 = model_of(0)
    nv_, B = m0.n_valves, y0.shape[0]
    vscale = _scales(m0, spec.meters)[0]
    on = on > 0.5
    switches = on & (t_off < Ts[:, None])
    yv0 = y0[:, : 3 * nv_].reshape(B, nv_, 3)
    # the longest blocks first, so that short ones fill the tail: switched-on valves (~47 steps at
    # the env's tolerance), then switched-off ones still carrying current or moving (~32), then those
    # at rest (~12): 166 queue iterations at 256 envs against 178 with the switched-on ones first only
    # (a replay of the queue's schedule from the blocks' step counts, which reproduces the 178)
    astir = (jnp.abs(yv0[..., 0]) > 1e-3) | (jnp.abs(yv0[..., 1]) > 1e-3)  # > 1 mA or > 1 mm/s
    order = jnp.argsort(-(2 * on.astype(jnp.int32) + astir.astype(jnp.int32)).reshape(-1), stable=True)
    vprob = dict(lane=jnp.repeat(jnp.arange(B), nv_)[order], k=jnp.tile(jnp.arange(nv_), B)[order])

    def make(p):
        b, k = p["lane"], p["k"]
        rhs, zs0, jumps = _valve_problem(model_of(b), k, yv0[b, k], vscale[k], on[b, k], t_off[b, k],
                                         switches[b, k], p_ch[b], held, tgs[b])  # fmt: skip
        return _fused.loop(rhs, zs0, tgs[b, 0], tgs[b, -1], tgs[b], jumps, autonomous=held, **spec.opts)

    res = _fused.integrate_queue(make, vprob, _lanes(spec.queue * B))
    res = jax.tree_util.tree_map(lambda a: a[jnp.argsort(order)].reshape((B, nv_) + a.shape[1:]), res)
    return res.ys * vscale[None, :, None, :], res.z_final * vscale, res.num_steps, res.result


def chamber_queue(spec: _Spec, model_of, y0, tgs, ys_v, valve_steps):
    """Step 2 of the module docstring for a batch: the chamber blocks on their queue, the lanes whose
    valves took the most steps first, with the strokes of ``ys_v`` (`valve_queue`'s). Returns ys
    (B, G+1, n_c), final states, steps, codes."""
    m0 = model_of(0)
    nv_, B = m0.n_valves, y0.shape[0]
    cscale = _scales(m0, spec.meters)[1]
    corder = jnp.argsort(-jnp.sum(valve_steps, axis=-1), stable=True)

    def make(p):
        b = p["lane"]
        rhs, zs0, sparsity = _chamber_problem(model_of(b), y0[b, 3 * nv_ :], cscale, ys_v[b, :, :, 2].T,
                                              ys_v[b, :, :, 1].T, tgs[b], spec.meters)  # fmt: skip
        return _fused.loop(rhs, zs0, tgs[b, 0], tgs[b, -1], tgs[b], None, autonomous=False, sparsity=sparsity,
                           **spec.opts)  # fmt: skip

    res = _fused.integrate_queue(make, dict(lane=corder), _lanes(spec.queue * B / nv_, MAX_CHAMBER_LANES_CPU))
    res = jax.tree_util.tree_map(lambda a: a[jnp.argsort(corder)], res)
    return res.ys * cscale, res.z_final * cscale, res.num_steps, res.result


def _valve_problem(model: ValveChamberPlant, k, z0, vs, on_k, t_off_k, switches_k, p_ch, held: bool, tg):
    """Valve ``k``'s block over [0, tg[-1]] as `_fused` takes it: (step_rhs, scaled z0, jumps).
    ``p_ch`` (G+1,) [Pa] on ``tg``; ``held``: use p_ch[0]."""

    def step_rhs(t_start, t_stop):
        md = jnp.where(on_k & (t_start < t_off_k), 1.0, 0.0)  # the duty on this step (steps land on t_off)

        def f(t, z):
            pc = p_ch[0] if held else jnp.interp(t, tg, p_ch)
            return model.valve_block_rates(k, z * vs, md, pc) / vs

        return f

    jumps = jnp.where(switches_k, t_off_k, jnp.inf)[None]  # inf: no switch-off inside the interval
    return step_rhs, z0 / vs, jumps


def _valve_solve(model: ValveChamberPlant, k, z0, vs, on_k, t_off_k, switches_k, p_ch, held: bool, tg, opts: dict):
    """Valve ``k``'s block over [0, tg[-1]] (step 1 of the module docstring): states on ``tg``,
    final state, steps, result code (`_valve_problem`)."""
    step_rhs, zs0, jumps = _valve_problem(model, k, z0, vs, on_k, t_off_k, switches_k, p_ch, held, tg)
    res = _fused.integrate(step_rhs, zs0, tg[0], tg[-1], tg, jumps, autonomous=held, **opts)
    return res.ys * vs, res.z_final * vs, res.num_steps, res.result


def _chamber_problem(model: ValveChamberPlant, zc0, cscale, X, V, tg, meters: bool):
    """The chamber/piston block (and the meters) over [0, tg[-1]] as `_fused` takes it: (step_rhs,
    scaled z0, sparsity); the strokes from `hermite` of X, V (G+1, n_valves) [m, m/s] on ``tg``."""
    n_c = model.n_states - 3 * model.n_valves

    def step_rhs(t_start, t_stop):
        def f(t, z):
            yc = z * cscale
            rates, sigma = model.chamber_block_rates(hermite(t, tg, X, V), yc[:n_c])
            return (jnp.concatenate([rates, sigma]) if meters else rates) / cscale

        return f

    return step_rhs, zc0 / cscale, _chamber_sparsity(n_c, zc0.shape[0] - n_c)


def _chamber_solve(model: ValveChamberPlant, zc0, cscale, X, V, tg, meters: bool, opts: dict):
    """The chamber/piston block (step 2 of the module docstring, `_chamber_problem`): states on
    ``tg``, final state, steps, result code."""
    step_rhs, zs0, sparsity = _chamber_problem(model, zc0, cscale, X, V, tg, meters)
    res = _fused.integrate(step_rhs, zs0, tg[0], tg[-1], tg, None, autonomous=False, sparsity=sparsity, **opts)
    return res.ys * cscale, res.z_final * cscale, res.num_steps, res.result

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

Any `epcjax.models.ValveChamberPlant` can be split this way; the plant declares its block rates.

Differentiable like `epcjax.solve`: ``config.adjoint="forward"`` runs the blocks' loops for
forward-mode AD, the default ``"recursive"`` the checkpointed loops for reverse mode (the step
sizes are not differentiated).
"""

from __future__ import annotations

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
    model = model.for_fast_loop()
    nv_, n = model.n_valves, model.n_states
    nvs = 3 * nv_  # the valve blocks' states come first
    n_m = nv_ if meters else 0
    y0 = jnp.asarray(y0, float)
    if y0.shape != (n + n_m,):
        raise ValueError(f"y0 must have shape ({n + n_m},) ({model.name.upper()}{f' + {n_m} meters' if meters else ''}), "
                         f"got {y0.shape}")  # fmt: skip
    scale = np.asarray(model.state_scale, dtype=float)
    vscale = jnp.asarray(scale[:nvs].reshape(nv_, 3))
    cscale = jnp.asarray(np.concatenate([scale[nvs:], np.full(n_m, 1e-4)]))  # meters as `Metered`
    ip = model.chamber_pressure_index
    G = grid_intervals(n_sub, grid)
    Ts = jnp.asarray(Ts, float)
    tg = Ts * jnp.arange(G + 1) / G
    kind = "lax" if config.adjoint == "forward" else "checkpointed"
    opts = dict(rtol=config.rtol, atol=config.atol, dt0=config.dt0, pcoeff=config.pcoeff, icoeff=config.icoeff,
                max_steps=config.max_steps, kind=kind, solver=config.solver, control=config.step_control,
                checkpoints=config.checkpoints)  # fmt: skip
    on = jnp.asarray(on, float) > 0.5
    t_off = jnp.asarray(t_off, float)
    switches = on & (t_off < Ts)

    def valve_block(k, z0, vs, p_ch, held: bool):
        return _valve_solve(model, k, z0, vs, on[k], t_off[k], switches[k], p_ch, held, tg, opts)

    def chamber_block(zc0, X, V):
        return _chamber_solve(model, zc0, cscale, X, V, tg, meters, opts)

    yv0 = y0[:nvs].reshape(nv_, 3)
    p_ch = jnp.full((G + 1,), y0[nvs + ip])
    codes = []
    for sweep in range(sweeps):
        ys_v, zv, nv, cv = jax.vmap(valve_block, in_axes=(0, 0, 0, None, None))(
            jnp.arange(nv_), yv0, vscale, p_ch, sweep == 0
        )
        ys_c, zc, nc, cc = chamber_block(y0[nvs:], ys_v[:, :, 2].T, ys_v[:, :, 1].T)
        p_ch = ys_c[:, ip]
        codes += [cv, cc[None]]
    code = jnp.concatenate(codes)
    first_bad = jnp.argmax(code != _fused.SUCCESS)
    result = jnp.where(jnp.any(code != _fused.SUCCESS), code[first_bad], _fused.SUCCESS).astype(jnp.int32)
    y1 = jnp.concatenate([zv.reshape(-1), zc])
    every = G // n_sub
    fine = jnp.concatenate([ys_v[:, ::every][:, :n_sub].transpose(1, 0, 2).reshape(n_sub, nvs),
                            ys_c[::every][:n_sub]], axis=1)  # fmt: skip
    return y1, dict(y=fine, result=from_code(result), result_code=result, num_steps=nc + jnp.max(nv),
                    valve_steps=nv, chamber_steps=nc)  # fmt: skip


def _valve_solve(model: ValveChamberPlant, k, z0, vs, on_k, t_off_k, switches_k, p_ch, held: bool, tg, opts: dict):
    """Valve ``k``'s block over [0, tg[-1]] (step 1 of the module docstring): states on ``tg``,
    final state, steps, result code. ``p_ch`` (G+1,) [Pa] on ``tg``; ``held``: use p_ch[0]."""

    def step_rhs(t_start, t_stop):
        md = jnp.where(on_k & (t_start < t_off_k), 1.0, 0.0)  # the duty on this step (steps land on t_off)

        def f(t, z):
            pc = p_ch[0] if held else jnp.interp(t, tg, p_ch)
            return model.valve_block_rates(k, z * vs, md, pc) / vs

        return f

    jumps = jnp.where(switches_k, t_off_k, jnp.inf)[None]  # inf: no switch-off inside the interval
    res = _fused.integrate(step_rhs, z0 / vs, tg[0], tg[-1], tg, jumps, autonomous=held, **opts)
    return res.ys * vs, res.z_final * vs, res.num_steps, res.result


def _chamber_solve(model: ValveChamberPlant, zc0, cscale, X, V, tg, meters: bool, opts: dict):
    """The chamber/piston block (and the meters) over [0, tg[-1]] (step 2 of the module
    docstring), the strokes from `hermite` of X, V (G+1, n_valves) [m, m/s] on ``tg``."""
    n_c = model.n_states - 3 * model.n_valves

    def step_rhs(t_start, t_stop):
        def f(t, z):
            yc = z * cscale
            rates, sigma = model.chamber_block_rates(hermite(t, tg, X, V), yc[:n_c])
            return (jnp.concatenate([rates, sigma]) if meters else rates) / cscale

        return f

    sparsity = _chamber_sparsity(n_c, zc0.shape[0] - n_c)
    res = _fused.integrate(step_rhs, zc0 / cscale, tg[0], tg[-1], tg, None, autonomous=False, sparsity=sparsity,
                                **opts)  # fmt: skip
    return res.ys * cscale, res.z_final * cscale, res.num_steps, res.result

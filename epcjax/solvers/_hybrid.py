"""Exact hard-mode integration of M0: its hybrid automaton, phase by phase, with diffrax events.

Two switches of Tables 2.2-2.6 define *sliding* surfaces on which a plain ``jnp.where`` model
chatters forever under an adaptive solver, however the solver is tuned:

* Coulomb friction (Table 2.6): the exact (Filippov) solution sticks at v_pst = 0 while
  |F_applied| <= F_c = mu_pst (p_ch - p_amb) A_pst;
* the power stage (Table 2.2): after a switch-off the avalanche HM2 (-47 V) drives the current
  to 0, where HM3 holds it at exactly 0; a where-branch on ``i > 0`` flips between the two on
  round-off (i = 1e-25 A -> -47 V -> i < 0 -> 0 V -> ...).

This module integrates the automaton exactly. A phase is one jitted `diffrax.diffeqsolve` of
M0 with its `HybridMode` fixed; it ends at the next input switching instant or at a
terminating `diffrax.Event` (time located by a Newton root find):

* slip (direction s = +-1, F_fr = s F_c) ends when s v_pst falls below -V_TOL (the piston
  stops); the host then sets v_pst = 0 and sticks if |F_applied| <= F_c, else slips towards
  F_applied;
* stick (F_fr = F_applied, so dv/dt = dx/dt = 0) ends when |F_applied| exceeds F_c + F_TOL;
* an avalanching coil (md = 0, i > 0) ends its phase when i crosses 0; the host sets i = 0
  and marks the valve released (u_term = 0 held exactly until the valve is switched on).

All phases share one compilation (the modes are leaves). V_TOL, F_TOL only make each event
condition start strictly positive; nothing is smoothed. Every other switch (valve seat and
stop, flow area, choked flow, piston limits) is evaluated exactly inside the phases.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..models.m0 import SLIP, STICK, HybridMode
from ._config import SolverConfig
from ._integrate import solve_jit
from ._results import RESULTS, from_code, result_code
from ._trajectory import Trajectory

V_TOL = 1e-9  # m/s: a slip phase ends once the velocity has reversed by this much
F_TOL = 1e-6  # N: a stick phase ends once |F_applied| exceeds F_c by this much
EVENT_CODE = int(result_code(RESULTS.event_occurred))
CURRENTS = np.array([0, 3, 6, 9])  # indices of i_sl, i_bl, i_se, i_be in (2.46)
V_PST = 14  # index of v_pst in (2.46)


def _forces(model, inputs, t, y):
    a = model.algebraic(y, inputs(t, y, model))
    return model.piston_forces(a)


_forces_jit = eqx.filter_jit(_forces)


def _phase_condition(t, y, args, **kwargs):
    """Positive inside the current phase; the first down-crossing of any part ends it."""
    model, inputs, scale = args
    y = y * scale  # the solver's state is scaled (epcjax.solve)
    applied, F_c = _forces(model, inputs, t, y)
    mode = model.mode
    friction = jnp.where(mode.friction == SLIP, (mode.direction * y[V_PST] + V_TOL) / 1e-3,
                         (F_TOL + F_c - jnp.abs(applied)) / 1e3)  # fmt: skip
    md = inputs(t, y, model)
    avalanche = (md <= 0.0) & (~mode.released)
    currents = jnp.where(avalanche, y[CURRENTS], 1.0)  # [A]
    return jnp.minimum(friction, jnp.min(currents))


# Bisection on the step that triggered (diffrax passes it as the bracket): robust where the
# condition has a kink (the min over its parts), which Newton is not.
PHASE_EVENT = diffrax.Event(_phase_condition, root_finder=optx.Bisection(rtol=1e-12, atol=1e-12), direction=False)


def _modes_at(model, inputs, t, y, friction, direction):
    """Released flags at a phase start: a switched-off coil without current is released."""
    md = np.asarray(inputs(jnp.asarray(t), jnp.asarray(y), model))
    released = (md <= 0.0) & (y[CURRENTS] <= 0.0)
    return HybridMode(friction=friction, direction=direction, released=released)


def _friction_at_rest(model, inputs, t, y):
    """The friction phase of a piston at rest: stick if |F_applied| <= F_c, else slip towards F_applied."""
    # t and y as arrays: equinox's filter_jit treats a Python float as static, and a new phase
    # start time would recompile (~1 s each on the CPU; 30 s of a 1.4 s clutching run)
    t, y = jnp.asarray(t, dtype=float), jnp.asarray(y, dtype=float)
    applied, F_c = (float(v) for v in _forces_jit(model, inputs, t, y))
    if abs(applied) <= F_c:
        return STICK, 0.0
    return SLIP, float(np.sign(applied))


def solve_hybrid(model, inputs, y0, t0, t1, ts, config: SolverConfig, *, progress=False,
                 max_phases: int = 2000) -> Trajectory:  # fmt: skip
    """Solve hard-mode M0 phase by phase; returns a `Trajectory` like `epcjax.solve`.

    Step counts are summed over the phases (``num_phases`` is not part of `Trajectory`; the
    phases are the input intervals split at the friction and current events); ``result_code``
    is success, else the failing phase's result (``RESULTS.max_phases_reached`` if ``max_phases`` phases
    did not reach t1).
    """
    ts_np = np.asarray(ts, dtype=float)
    t0, t1 = float(t0), float(t1)
    jumps = inputs.jump_times()
    jumps = np.zeros(0) if jumps is None else np.asarray(jumps, dtype=float)
    y = np.array(y0, dtype=float)
    out = np.full((ts_np.size, y.size), np.nan)
    filled = np.zeros(ts_np.size, dtype=bool)
    t_start = t0
    steps = accepted = rejected = 0
    if y[V_PST] != 0.0:
        friction, direction = SLIP, float(np.sign(y[V_PST]))
    else:
        friction, direction = _friction_at_rest(model, inputs, t_start, y)
    code = int(result_code(RESULTS.max_phases_reached))
    bar = None
    if progress:  # one bar over simulated time (not one per phase)
        from tqdm.auto import tqdm

        bar = tqdm(total=t1 - t0, unit="s sim", desc="M0 hard (phases)", bar_format="{l_bar}{bar}| {n:.3f}/{total:.3f} s")
    for _ in range(max_phases):
        later = jumps[(jumps > t_start) & (jumps < t1)]
        t_end_phase = float(later.min()) if later.size else t1
        if friction == STICK:
            friction, direction = _friction_at_rest(model, inputs, t_start, y)
        mode = _modes_at(model, inputs, t_start, y, friction, direction)
        phase_model = eqx.tree_at(lambda m: m.mode, model, mode)
        seg = solve_jit(phase_model, inputs, jnp.asarray(y), jnp.asarray(t_start), jnp.asarray(t_end_phase),
                         jnp.asarray(np.clip(ts_np, t_start, t_end_phase)), config, False, PHASE_EVENT)  # fmt: skip
        seg_code, t_end = int(seg.result_code), float(seg.t_reached)
        steps += int(seg.num_steps)
        accepted += int(seg.num_accepted)
        rejected += int(seg.num_rejected)
        take = (~filled) & (ts_np >= t_start) & (ts_np <= t_end)
        out[take] = np.asarray(seg.y)[take]
        filled |= take
        y = np.array(seg.y_final, dtype=float)
        if bar is not None:
            bar.update(t_end - t_start)
        t_start = t_end
        if seg_code not in (0, EVENT_CODE):
            code = seg_code
            break
        if seg_code == 0 and t_end >= t1:
            code = 0
            break
        if seg_code == EVENT_CODE:
            md = np.asarray(inputs(jnp.asarray(t_end), jnp.asarray(y), phase_model))
            avalanche = (md <= 0.0) & ~np.asarray(mode.released)
            y[CURRENTS] = np.where(avalanche & (y[CURRENTS] <= 1e-12), 0.0, y[CURRENTS])
            if friction == SLIP and direction * y[V_PST] <= 0.0:
                y[V_PST] = 0.0  # the piston stopped
                friction, direction = _friction_at_rest(model, inputs, t_end, y)
            # a stick phase that ended (breakaway) is re-decided at the next phase start
    if bar is not None:
        bar.close()
    if code != 0:
        out[~filled] = np.inf
    return Trajectory(
        t=jnp.asarray(ts_np), y=jnp.asarray(out), y_final=jnp.asarray(y),
        result=from_code(code), t_reached=jnp.asarray(t_start),
        num_steps=jnp.asarray(steps), num_accepted=jnp.asarray(accepted), num_rejected=jnp.asarray(rejected),
        model_name=model.name, state_names=model.state_names, path="hybrid",
    )  # fmt: skip

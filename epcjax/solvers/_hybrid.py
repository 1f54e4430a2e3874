"""Exact hard-mode solves of a hybrid plant: its automaton, phase by phase, with diffrax events.

Some switches of a plant define *sliding* surfaces on which a plain ``jnp.where`` model chatters
forever under an adaptive solver, however it is tuned (on M0: Coulomb friction, Table 2.6, whose
exact Filippov solution sticks at v_pst = 0, and the power stage's avalanche, Table 2.2, which
drives a released coil's current to exactly 0). A `epcjax.models.HybridPlant` declares its
automaton; this module integrates it exactly:

* a phase is one jitted `diffrax.diffeqsolve` of the plant with its discrete mode fixed (the
  configured solver: Rodas5P by default); it ends at the next input switching instant or at a
  terminating `diffrax.Event` on `HybridPlant.phase_condition` (located by bisection);
* between phases the plant decides its next mode on the host (`HybridPlant.start_phase`) and
  applies the resets of an event (`HybridPlant.after_event`).

All phases share one compilation (the modes are leaves). Nothing is smoothed.
"""

from __future__ import annotations

import diffrax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ..models.base import HybridPlant
from ._config import SolverConfig
from ._integrate import solve_jit
from ._results import RESULTS, from_code, result_code
from ._trajectory import Trajectory

EVENT_CODE = int(result_code(RESULTS.event_occurred))


def _phase_condition(t, y, args, **kwargs):
    """Positive inside the current phase (the plant's condition on the unscaled state)."""
    model, inputs, scale = args
    return model.phase_condition(t, y * scale, inputs)


# Bisection on the step that triggered (diffrax passes it as the bracket): robust where the
# condition has a kink (a min over its parts), which Newton is not.
PHASE_EVENT = diffrax.Event(_phase_condition, root_finder=optx.Bisection(rtol=1e-12, atol=1e-12), direction=False)


def solve_hybrid(model: HybridPlant, inputs, y0, t0, t1, ts, config: SolverConfig, *, progress=False,
                 max_phases: int = 2000) -> Trajectory:  # fmt: skip
    """Solve a hard-mode `HybridPlant` phase by phase; returns a `Trajectory` like `epcjax.solve`
    (``path="hybrid"``).

    Step counts are summed over the phases (the input intervals split at the plant's events);
    ``result`` is success, else the failing phase's result (``RESULTS.max_phases_reached`` if
    ``max_phases`` phases did not reach t1).
    """
    if not isinstance(model, HybridPlant):
        raise TypeError(f"solve_hybrid needs a HybridPlant, got a {type(model).__name__}")
    ts_np = np.asarray(ts, dtype=float)
    t0, t1 = float(t0), float(t1)
    jumps = inputs.jump_times()
    jumps = np.zeros(0) if jumps is None else np.asarray(jumps, dtype=float)
    y = np.array(y0, dtype=float)
    out = np.full((ts_np.size, y.size), np.nan)
    filled = np.zeros(ts_np.size, dtype=bool)
    t_start = t0
    steps = accepted = rejected = 0
    code = int(result_code(RESULTS.max_phases_reached))
    bar = None
    if progress:  # one bar over simulated time (not one per phase)
        from tqdm.auto import tqdm

        bar = tqdm(total=t1 - t0, unit="s sim", desc=f"{model.name.upper()} hard (phases)",
                   bar_format="{l_bar}{bar}| {n:.3f}/{total:.3f} s")  # fmt: skip
    phase_model = model
    for k in range(max_phases):
        later = jumps[(jumps > t_start) & (jumps < t1)]
        t_end_phase = float(later.min()) if later.size else t1
        phase_model = phase_model.start_phase(inputs, t_start, y, first=k == 0)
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
            y, phase_model = phase_model.after_event(inputs, t_end, y)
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

"""The fused fast loop: a whole adaptive Rosenbrock solve in one `equinox.internal.while_loop`.

Why not `diffrax.diffeqsolve` for the default solve: on the CPU the cost of a solve is per step,
and diffrax's general-purpose loop spends tens of microseconds of bookkeeping per step, as much
as a Rosenbrock step of M0 itself. This loop does only what the plants need: PID step-size
control with the factor limited and no growth after a rejection (Hairer's rule: removes the
reject/accept ping-pong at the valve impacts), steps that land exactly on the input's switching
instants (every stage of a step sees the input of that step), at most `StepControl.save_window`
output times per step written in one scatter, quantised step sizes for a bit-exact replay in
reverse mode. The step itself (stages, error estimate, dense output) is the solver object's
`AbstractRosenbrock.rosenbrock_step`, the same code `diffeqsolve` runs.

``kind="lax"`` serves forward-mode AD (jvp/jacfwd), ``kind="checkpointed"`` reverse mode (like
diffrax's `RecursiveCheckpointAdjoint`); both vmap.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp

from ._results import RESULTS, result_code
from ._controller import QuantisedPIDController, StepControl
from ._rosenbrock import AbstractRosenbrock, Rodas5P, Sparsity, dense_value

SUCCESS = int(result_code(RESULTS.successful))
MAX_STEPS = int(result_code(RESULTS.max_steps_reached))
DT_MIN = int(result_code(RESULTS.dt_min_reached))
NONFINITE_STATE = int(result_code(RESULTS.nonfinite_state))


class Result(NamedTuple):
    ys: jax.Array  # (n_t, n) on ts (inf where not reached)
    z_final: jax.Array
    t_final: jax.Array
    num_steps: jax.Array
    num_accepted: jax.Array
    num_rejected: jax.Array
    result: jax.Array  # integer code of a `RESULTS` item


class _State(NamedTuple):
    t: jax.Array
    z: jax.Array
    h: jax.Array
    prev_inv_err: jax.Array
    prev_rejected: jax.Array
    save_index: jax.Array
    ys: jax.Array
    num_steps: jax.Array
    num_accepted: jax.Array
    num_rejected: jax.Array
    result: jax.Array


class Loop(NamedTuple):
    """One problem's fused loop, unrun: its initial state, ``cond`` and ``body`` (`integrate`)."""

    init: _State
    cond: Callable[[_State], jax.Array]
    body: Callable[[_State], _State]
    max_steps: int
    t1: jax.Array
    n_save: int


def integrate(step_rhs: Callable, z0, t0, t1, ts, jumps, *, kind: str = "lax", checkpoints: int | None = None,
              **kw) -> Result:  # fmt: skip
    """Integrate dz/dt = f(t, z) from ``t0`` to ``t1``, saving on ``ts`` (non-decreasing, inside
    [t0, t1]): the while loop of `loop`'s pieces (its arguments and ``kind``, ``checkpoints``).

    ``kind="checkpointed"`` only: ``checkpoints`` step states are kept for the backward pass;
    ``None``: all ``max_steps`` (nothing is recomputed; memory ``max_steps`` carries, allocated
    only under reverse-mode AD), else at most this many (the backward pass recomputes steps from
    them; `quantise` keeps the replay on the forward steps).

    A solver with ``rolled_stages=None`` (the default) under ``kind="checkpointed"`` runs with its
    stages unrolled, except under reverse-mode AD, which differentiates the same loop with rolled
    stages (`_stages_by_use`), unless it is a W-method (`rolled_under_reverse`)."""
    solver = kw.get("solver") or Rodas5P()
    if kind == "checkpointed" and rolled_under_reverse(solver):
        return _stages_by_use(step_rhs, z0, t0, t1, ts, jumps, checkpoints, solver, kw)
    return run(loop(step_rhs, z0, t0, t1, ts, jumps, kind=kind, **kw), kind, checkpoints)


def rolled_under_reverse(solver: AbstractRosenbrock) -> bool:
    """Whether reverse-mode AD differentiates ``solver``'s loop with rolled stages (`stages_by_use`):
    ``rolled_stages=None`` and not a W-method. A W-method holds its Jacobian for AD, so its
    backward pass is small, and unrolled it already compiles within the 15 s target: rolled,
    ROS34PW2's M0 gradient ran 1.24x longer (9 rounds side by side) for a first call of 12.3
    against 14.8 s (one process, one-off; docs/performance.md "Compile time")."""
    return solver.rolled_stages is None and not solver.tableau.w_method


def _stages_by_use(step_rhs, z0, t0, t1, ts, jumps, checkpoints, solver: AbstractRosenbrock, kw) -> Result:
    """The checkpointed loop of `integrate` with its stages chosen by use (`stages_by_use`)."""
    dtype = jnp.result_type(z0, float)
    t_ex = jnp.zeros((), dtype)
    # the vector field's closed-over arrays (parameters, inputs) as explicit leaves of the custom VJP
    field = eqx.filter_closure_convert(lambda a, b, t, z: step_rhs(a, b)(t, z), t_ex, t_ex, t_ex,
                                       jnp.zeros(jnp.shape(z0), dtype))  # fmt: skip
    dyn, static = eqx.partition(kw, eqx.is_array)

    def solve_with(rolled: bool, operands) -> Result:
        field, z0, t0, t1, ts, jumps, dyn = operands
        opts = eqx.combine(dyn, static) | {"solver": dataclasses.replace(solver, rolled_stages=rolled)}
        lp = loop(lambda a, b: lambda t, z: field(a, b, t, z), z0, t0, t1, ts, jumps, kind="checkpointed", **opts)
        return run(lp, "checkpointed", checkpoints)

    return stages_by_use(solve_with, (field, z0, t0, t1, ts, jumps, dyn))


def stages_by_use(solve_with: Callable, operands):
    """``solve_with(False, operands)`` (unrolled stages) when it is run, and its twin
    ``solve_with(True, operands)`` (rolled stages) when it is differentiated in reverse mode: a
    custom VJP whose forward pass is the rolled twin's `jax.vjp`; ``operands`` a pytree (its
    array leaves are what can be differentiated). The default of `AbstractRosenbrock.rolled_stages`
    under the checkpointed loop (`integrate`, `epcjax.solve`).

    Why: unrolled stages make the fastest plain solve (a rolled M0 solve runs 1.3-1.6x longer),
    while the backward pass of unrolled stages holds the transposes of every stage (8 for
    Rodas5P): the first reverse gradient of an M0 solve compiles 1.6-1.8x as long as with rolled
    stages, and runs 1.06x as long (bench/stage_forms.py, bench/compile_time.py;
    docs/performance.md "Compile time"). The two differ by rounding only (a step sequence may
    part where a rounding tips an acceptance): the value a `jax.value_and_grad` returns is the
    rolled twin's. Under a jit that is differentiated afterwards, both are traced (the primal
    when the jit is traced, the twin when it is differentiated); called under `jax.grad`
    directly, only the twin is."""

    @eqx.filter_custom_vjp
    def by_use(operands):
        return solve_with(False, operands)

    out_struct = {}  # the output's array shapes, recorded when the forward pass is traced

    def fwd(perturbed, operands):
        # only what the caller differentiates (not t0, t1, ts and the jumps unless it does)
        diff, fixed = eqx.partition(operands, perturbed)
        out, vjp = eqx.filter_vjp(lambda d: solve_with(True, eqx.combine(d, fixed)), diff)
        out_struct["out"] = jax.tree.map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x))
                                         if eqx.is_array(x) else None, out)  # fmt: skip
        return out, vjp

    def bwd(vjp, cotangent, perturbed, operands):
        del perturbed, operands

        def dense(c, like):  # an output the caller did not differentiate comes as None
            if like is None or not jnp.issubdtype(like.dtype, jnp.inexact):
                return None
            return jnp.zeros(like.shape, like.dtype) if c is None else c

        cotangent = jax.tree.map(dense, cotangent, out_struct["out"], is_leaf=lambda x: x is None)
        return vjp(cotangent)[0]

    by_use.def_fwd(fwd)
    by_use.def_bwd(bwd)
    return by_use(operands)


def run(lp: Loop, kind: str = "lax", checkpoints: int | None = None) -> Result:
    """Run a `Loop` to its end as one while loop of ``kind`` (`integrate`'s ``checkpoints``)."""
    # every step kept (checkpoints == max_steps) is equinox's special case without recomputation
    # and without the treeverse bookkeeping: a reverse gradient in less than half the time of
    # equinox's default sqrt(2 max_steps) checkpoints (bench/gradients.py)
    ck = lp.max_steps if checkpoints is None else min(int(checkpoints), lp.max_steps)
    final = eqxi.while_loop(lp.cond, lp.body, lp.init, max_steps=lp.max_steps, buffers=lambda st: st.ys, kind=kind,
                            **({"checkpoints": ck} if kind == "checkpointed" else {}))  # fmt: skip
    return finish(lp, final)


def finish(lp: Loop, final: _State) -> Result:
    """The `Result` of a loop's final state."""
    result = jnp.where(final.t >= lp.t1, SUCCESS, jnp.where(final.result != SUCCESS, final.result, MAX_STEPS))
    return Result(final.ys[: lp.n_save], final.z, final.t, final.num_steps, final.num_accepted, final.num_rejected,
                  result)  # fmt: skip


def loop(
    step_rhs: Callable,
    z0,
    t0,
    t1,
    ts,
    jumps,
    *,
    rtol,
    atol,
    dt0,
    pcoeff,
    icoeff,
    max_steps: int,
    kind: str = "lax",
    solver: AbstractRosenbrock | None = None,
    control: StepControl | None = None,
    autonomous: bool = False,
    fixed_steps: int = 0,
    sparsity: Sparsity | None = None,
) -> Loop:
    """The fused loop of dz/dt = f(t, z) from ``t0`` to ``t1``, saving on ``ts`` (non-decreasing,
    inside [t0, t1]), as its pieces (`Loop`); `integrate` runs it.

    Args:
        step_rhs: ``step_rhs(t_start, t_stop) -> f(t, z)``: the vector field for one step that
            starts at ``t_start``; stage times are clamped to ``[t_start, t_stop]``, where
            ``t_stop`` lies before the next switching instant.
        jumps: switching instants (sorted, may lie outside [t0, t1]) or ``None``.
        rtol, atol: mixed error test on the RMS norm of ``err / (atol + rtol max(|z|, |z_new|))``.
        max_steps: step budget (accepted + rejected), as diffrax's.
        kind: ``"lax"`` (forward-mode AD) or ``"checkpointed"`` (reverse-mode AD): the loop it is
            built for (rolled or unrolled stages by default, the fixed-step save loop).
        autonomous: f does not depend on t within a step (skip df/dt).
        solver: the Rosenbrock method (default `Rodas5P`); control: `StepControl` settings.
        sparsity: a `Sparsity` of df/dz (fewer evaluations for the Jacobian), or ``None``.
        fixed_steps: ``N > 0``: exactly N equal steps, no error control and no landing on
            switching instants (each step holds the input of its start); for short intervals
            with a constant input (the 5 ms control steps of a sampled-data loop).
    """
    solver = Rodas5P() if solver is None else solver
    control = StepControl() if control is None else control
    SAVE_WINDOW = control.save_window
    dtype = jnp.result_type(z0, float)
    z0 = jnp.asarray(z0, dtype)
    n = z0.shape[0]
    t0 = jnp.asarray(t0, dtype)
    t1 = jnp.asarray(t1, dtype)
    ts = jnp.asarray(ts, dtype)
    nts = ts.shape[0]
    jumps = None if jumps is None or jumps.shape[-1] == 0 else jnp.asarray(jumps, dtype)
    k_err = solver.error_order(None)
    ctrl = QuantisedPIDController(rtol=rtol, atol=atol, pcoeff=pcoeff, icoeff=icoeff, jump_ts=jumps, control=control)

    # forward-mode AD compiles the tangents of every stage: rolled stages put them in once
    rolled = (kind == "lax") if solver.rolled_stages is None else solver.rolled_stages
    fixed = fixed_steps > 0
    h_fixed = (t1 - t0) / max(fixed_steps, 1)

    def body(st: _State) -> _State:
        t, z = st.t, st.z
        if fixed:
            t_new = jnp.where(st.num_steps + 1 >= fixed_steps, t1, t0 + (st.num_steps + 1) * h_fixed)
            h = t_new - t
            t_stop = t_new
        else:
            nxt = ctrl.next_jump(t)
            # no step covers more than SAVE_WINDOW output times
            cap = jnp.where(st.save_index + SAVE_WINDOW - 1 < nts, ts[jnp.minimum(st.save_index + SAVE_WINDOW - 1, nts - 1)], jnp.inf)
            cap = jnp.where(cap > t, cap, jnp.inf)
            t_end = jnp.minimum(t1, nxt)
            t_new, lands = ctrl.land(t, st.h, t_end)
            capped = (t_new > cap) & ~(lands & (nxt <= t1) & (t_end <= cap))
            t_new = jnp.where(capped, cap, t_new)
            lands = lands & ~capped
            # A lane that is done (t1 reached, failed or out of steps) still runs the body under
            # vmap (its result is discarded by the batched while loop's select), with t_new = t:
            # h = 0 would make W, the stage couplings C/h and the dense output infinite, and in
            # reverse mode the select's zero cotangent times those infinities is NaN, poisoning
            # the gradient of every lane that shares a parameter (a vmapped jax.grad of
            # two M0 solves whose lanes finished at different iterations).
            # A done lane takes a small trial step instead (at most dt0: its stages stay near z),
            # discarded like before; a live lane's step is unchanged.
            live = (t < t1) & (st.result == SUCCESS) & (st.num_steps < max_steps)
            h = jnp.where(live, t_new - t, jnp.minimum(st.h, dt0))
            t_stop = jnp.where(lands & (nxt <= t1), jnp.nextafter(t_end, -jnp.inf), t_new)
            t_stop = jnp.maximum(t_stop, t)
        f = step_rhs(t, t_stop)
        z_new, err, D = solver.rosenbrock_step(f, t, z, h, t_stop, autonomous=autonomous, sparsity=sparsity,
                                               rolled=rolled)  # fmt: skip
        accept, finite, h_next, inv_err = ctrl.decide(h, z, z_new, err, st.prev_inv_err, st.prev_rejected, k_err,
                                                      force_accept=fixed, ok=st.result == SUCCESS)  # fmt: skip

        ys = st.ys
        if not fixed:
            # one scatter of the (up to SAVE_WINDOW) valid rows; the others go to a spare last row
            # that is dropped at the end, so that every output row is written once (the
            # checkpointed loop's reverse pass needs that; an out-of-bounds "drop" does not work
            # there: equinox reads the cotangent back with a clamped index). Predicated single-row
            # writes instead would copy the whole buffer on every write.
            ks = st.save_index + jnp.arange(SAVE_WINDOW, dtype=st.save_index.dtype)
            kk = jnp.minimum(ks, nts - 1)
            valid = accept & (ks < nts) & (ts[kk] <= t_new)
            th = jnp.clip((ts[kk] - t) / h, 0.0, 1.0)[:, None]
            vals = dense_value(th, z, z_new, D)
            ys = ys.at[jnp.where(valid, ks, nts)].set(vals)
            n_saved = jnp.sum(valid, dtype=st.save_index.dtype)
        if fixed:  # fixed steps are not capped: save with a loop
            def save_cond(ss):
                k, _ = ss
                return accept & (k < nts) & (ts[jnp.minimum(k, nts - 1)] <= t_new)

            def save_body(ss):
                k, ys = ss
                th = jnp.clip((ts[k] - t) / h, 0.0, 1.0)
                val = dense_value(th, z, z_new, D)
                return k + 1, ys.at[k].set(val)

            save_index, ys = eqxi.while_loop(save_cond, save_body, (st.save_index, ys), max_steps=nts,
                                             buffers=lambda ss: ss[1], kind=kind, checkpoints=nts)  # fmt: skip
        else:
            save_index = st.save_index + n_saved

        tiny = ctrl.is_tiny(h_next, t)
        if fixed:
            h_next = h_fixed
            result = jnp.where(finite, st.result, NONFINITE_STATE)
        else:
            result = jnp.where(~accept & tiny, DT_MIN, st.result)
        return _State(
            t=jnp.where(accept, t_new, t),
            z=jnp.where(accept, z_new, z),
            h=h_next,
            prev_inv_err=jnp.where(accept, inv_err, st.prev_inv_err),
            prev_rejected=~accept,
            save_index=save_index,
            ys=ys,
            num_steps=st.num_steps + 1,
            num_accepted=st.num_accepted + accept.astype(st.num_accepted.dtype),
            num_rejected=st.num_rejected + (~accept).astype(st.num_rejected.dtype),
            result=result,
        )

    if fixed:
        max_steps = fixed_steps

    def cond(st: _State):
        return (st.t < t1) & (st.result == SUCCESS) & (st.num_steps < max_steps)

    zero = jnp.asarray(0, jnp.int32)
    init = _State(
        t=t0, z=z0, h=jnp.asarray(h_fixed if fixed else dt0, dtype), prev_inv_err=jnp.asarray(1.0, dtype),
        prev_rejected=jnp.asarray(False), save_index=zero,
        ys=jnp.full((nts + (0 if fixed else 1), n), jnp.inf, dtype),
        num_steps=zero, num_accepted=zero, num_rejected=zero, result=jnp.asarray(SUCCESS, jnp.int32),
    )  # fmt: skip
    return Loop(init, cond, body, max_steps, t1, nts)


# `integrate_queue` collects at most ceil(n_slots / COLLECT_FRACTION) finished lanes per iteration:
# the M0 env's transition at 256 envs 1.07-1.09x collecting every lane (4: 0.99-1.08x, 16: 0.96x)
COLLECT_FRACTION = 8


def integrate_queue(make: Callable[[object], Loop], problems, n_slots: int) -> Result:
    """Integrate N independent problems on ``n_slots`` lanes that take the next problem from a
    queue as soon as theirs is done: each problem's steps are those of `integrate` (the same
    `Loop`), the results stacked with a leading axis N.

    Why: a vmapped while loop runs every lane until the slowest is done, so each lane pays the
    slowest lane's step count (the M0 env's valve blocks: 35 steps on average, 106 for the
    slowest of 1,024). Here the loop runs until the queue is empty, at ``n_slots`` lanes per
    iteration. Why hand-written: neither JAX nor diffrax schedules a batch of adaptive solves
    onto fewer lanes.

    Args:
        make: ``make(problem) -> Loop`` for one problem (the leaves of ``problems`` without their
            leading axis; traced under vmap).
        problems: a pytree of arrays with a leading axis N, in queue order (problems likely to take
            the most steps first: the last ones taken set the tail).
        n_slots: lanes (static; at most N are used; with N, the plain vmapped loop).

    Each iteration stores the results of at most ceil(``n_slots`` / `COLLECT_FRACTION`) lanes
    whose problem has ended and loads their next problems; a lane beyond that waits an iteration.

    Forward only: the lanes' problems are assigned inside the loop, so it is not reverse-mode
    differentiable (`integrate` under vmap is); forward-mode AD (jvp) and vmap work.
    """
    tree = jax.tree_util
    N = tree.tree_leaves(problems)[0].shape[0]
    W = max(1, min(int(n_slots), N))
    if W == N:  # a lane per problem: the plain vmapped loop (no queue to keep)
        return jax.vmap(lambda p: run(make(p)))(problems)
    K = max(1, -(-W // COLLECT_FRACTION))  # lanes collected per iteration: an iteration copies K lanes' outputs, not W

    def take(idx):
        return tree.tree_map(lambda a: a[jnp.minimum(idx, N - 1)], problems)

    def step(p, st):
        lp = make(p)
        live = lp.cond(st)
        new = lp.body(st)
        # every field but ys selected between the body's and the old state: a done lane's body
        # writes rows only at and beyond its save_index, which `collect` masks. (Selecting ys too
        # cost a select and two copies of the whole output buffer per iteration: the M0 valve
        # queue at 256 envs 1.33x faster without them, side by side; docs/performance.md.)
        new = tree.tree_map(lambda a, b: jnp.where(live, a, b), new._replace(ys=st.ys), st)._replace(ys=new.ys)
        return new, lp.cond(new)

    def refill(p):
        return make(p).init

    def collect(p, st):
        # rows at and beyond save_index were not reached by this problem (they may hold a previous
        # problem's samples, or a done lane's discarded trial step): inf, as in a fresh buffer
        ys = jnp.where(jnp.arange(st.ys.shape[0])[:, None] < st.save_index, st.ys, jnp.inf)
        return finish(make(p), st._replace(ys=ys))

    def body(q):
        idx, slots, nxt, out = q
        slots, live = jax.vmap(step)(take(idx), slots)
        done = ~live & (idx < N)  # holds a problem that has ended (this iteration or waiting)
        (pick,) = jnp.nonzero(done, size=K, fill_value=W)
        picked = pick < W
        at = jnp.minimum(pick, W - 1)
        mine = idx[at]
        res = jax.vmap(collect)(take(mine), tree.tree_map(lambda a: a[at], slots))
        out = tree.tree_map(lambda o, r: o.at[jnp.where(picked, mine, N)].set(r, mode="drop"), out, res)
        new = nxt + jnp.cumsum(picked, dtype=nxt.dtype) - 1
        fill = picked & (new < N)
        nxt_idx = jnp.where(fill, new, N).astype(idx.dtype)
        idx = idx.at[jnp.where(picked, pick, W)].set(nxt_idx, mode="drop")
        # a refilled lane keeps its ys (`collect` masks it): a second writer of the whole output
        # buffer per iteration would make XLA copy it
        fresh = jax.vmap(refill)(take(nxt_idx))._replace(ys=None)
        slots = tree.tree_map(lambda s, f: s.at[jnp.where(fill, pick, W)].set(f, mode="drop"), slots._replace(ys=None),
                              fresh)._replace(ys=slots.ys)  # fmt: skip
        return idx, slots, nxt + jnp.sum(picked, dtype=nxt.dtype), out

    idx0 = jnp.arange(W, dtype=jnp.int32)
    slots0 = jax.vmap(refill)(take(idx0))
    one = tree.tree_map(lambda a: a[0], slots0)
    shapes = jax.eval_shape(collect, take(jnp.int32(0)), one)
    out0 = tree.tree_map(lambda s: jnp.zeros((N,) + s.shape, s.dtype), shapes)
    q = jax.lax.while_loop(lambda q: jnp.any(q[0] < N), body, (idx0, slots0, jnp.asarray(W, jnp.int32), out0))
    return q[3]

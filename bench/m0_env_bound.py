"""Where the time of the M0 env goes, and the ceiling it puts on ClutchM0-v0's throughput.

    python bench/m0_env_bound.py [--batch 1024] [--steps 10]

The issue's target is >= 1e4 env steps/s for ``epcjax/ClutchM0-v0`` at batch 1024 on this
CPU. This benchmark measures, side by side in one process and on the env's own plant (the
metered M0, 20 states; in the env pieces and the step parts each lane's domain-randomised
parameters are traced arguments, as in the env):

1. **The env's pieces**: ``jax.vmap(core.step)`` (transition + auto-reset),
   ``jax.vmap(core.transition)`` alone and ``jax.vmap(core.reset)`` alone, each as a
   ``lax.scan`` over ``--steps`` env steps of uniform random duty actions inside one jit
   (`_wp.interleaved`: medians of alternating calls). The solver steps per env step come from
   ``info["solver_steps"]``: their mean, and the mean over env steps of the slowest lane's
   count (a vmapped adaptive loop runs until its slowest lane is done).
2. **The per-lane costs of one Rodas5P step's parts** at the same batch, each in a jitted
   ``fori_loop`` of dependent iterations: one vector-field evaluation, the coloured
   finite-difference Jacobian (1 + n_colours evaluations in one batched call), the inverse of
   W (20 x 20) and one W^-1 matvec. (Timed alone; inside the solver's loop XLA fuses and
   overlaps some of them, so their sum can exceed the measured cost of a loop iteration.)
3. **Estimated ceilings** on env steps/s, each from the parts timed alone (so estimates, not
   strict bounds: see 2.): (a) the vector-field evaluations of a step alone (the FD Jacobian's
   and the s - 1 further stages') at the mean step count, i.e. free linear algebra, no lockstep
   waste, no set-up; (b) the sum of the parts at the mean step count; against (c) the measured
   env; and (d) for a scheme that split the valve blocks from the chamber/piston block: the
   steps of one valve's transient alone (3 states, one pulse per 5 ms; the small and the big
   load valve) for the two valves that switch in each interval. And the budget the target
   leaves per solver step and lane.

Writes bench/results/m0_env_bound.json and .md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import _wp
from _common import machine, write

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from envs.core import TS, ClutchCore  # noqa: E402

from epcjax.solvers import _fused, _rosenbrock  # noqa: E402
from epcjax.models import Metered  # noqa: E402
from epcjax.inputs import DutySchedule  # noqa: E402
from epcjax.models.m0 import M0  # noqa: E402

TARGET = 1e4  # env steps/s at batch 1024, the former target for the M0 env


def env_pieces(core: ClutchCore, params, batch: int, n_steps: int, rounds: int) -> dict:
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    _, state0 = jax.vmap(core.reset, in_axes=(0, None))(keys, params)
    lo, hi = jnp.asarray(core.action_low), jnp.asarray(core.action_high)

    def rollout_of(fn):
        @jax.jit
        def rollout(state, key):
            def body(st, k):
                ka, ks = jax.random.split(k)
                a = lo + (hi - lo) * jax.random.uniform(ka, (batch, core.action_dim))
                out = jax.vmap(fn, in_axes=(0, 0, 0, None))(jax.random.split(ks, batch), st, a, params)
                return out[1], out[5]["solver_steps"]

            return jax.lax.scan(body, state, jax.random.split(key, n_steps))

        return rollout

    @jax.jit
    def resets(key):
        def body(acc, k):
            obs, _ = jax.vmap(core.reset, in_axes=(0, None))(jax.random.split(k, batch), params)
            return acc + jnp.sum(obs), None

        return jax.lax.scan(body, jnp.zeros((), jnp.float32), jax.random.split(key, n_steps))[0]

    step, trans = rollout_of(core.step), rollout_of(core.transition)
    t = time.perf_counter()
    # the timed rollouts start from the state after one rollout from rest (the first control
    # steps from rest are not typical: the chamber is at ambient pressure)
    state1, _ = jax.block_until_ready(step(state0, jax.random.PRNGKey(1)))
    compile_s = time.perf_counter() - t
    key = jax.random.PRNGKey(2)
    _, n_solver = step(state1, key)
    n_solver = np.asarray(n_solver)  # (n_steps, batch)
    tm = _wp.interleaved({
        "step": lambda: jax.block_until_ready(step(state1, key)),
        "transition": lambda: jax.block_until_ready(trans(state1, key)),
        "reset": lambda: jax.block_until_ready(resets(key)),
    }, rounds=rounds)  # fmt: skip
    out = dict(first_call_s=compile_s, solver_steps_mean=float(n_solver.mean()),
               solver_steps_slowest_lane=float(n_solver.max(axis=1).mean()))  # fmt: skip
    for k, v in tm.items():
        out[k] = dict(median_s=v["median_s"], min_s=v["min_s"], per_s=batch * n_steps / v["median_s"])
    return out


def part_costs(core: ClutchCore, params, batch: int, iters: int, rounds: int) -> dict:
    """Per-lane seconds of the parts of one Rodas5P step of the env's plant, at ``batch`` lanes."""
    keys = jax.random.split(jax.random.PRNGKey(3), batch)
    _, st = jax.vmap(core.reset, in_axes=(0, None))(keys, params)
    plant0 = Metered(core.plant_model(core.default_params().plant, params.smoothing))
    scale = jnp.asarray(plant0.state_scale)
    sparsity = plant0.jacobian_sparsity()
    duty = jnp.tile(jnp.array([1.0, 1.0, 0.0, 0.0]), (batch, 1))  # both load valves switched on
    gamma = float(params.config.solver.tableau.gamma)
    h = 1e-5  # s: a typical step inside a valve transient

    def f_of(plant_p, d):
        fast = Metered(core.plant_model(plant_p, params.smoothing)).for_fast_loop()
        u = DutySchedule.constant(d, allow_ic1=True)
        return lambda t, z: fast.vector_field(t, z * scale, u(t, z * scale, fast)) / scale

    z0 = st.y / scale

    def loop(one):
        @jax.jit
        def run(z, plant_p):
            def body(_, zz):
                return zz + 1e-300 * jax.vmap(one)(plant_p, duty, zz)

            return jax.lax.fori_loop(0, iters, body, z)

        return run

    def vf(p, d, z):
        return f_of(p, d)(0.0, z)

    def jac(p, d, z):
        f0, J = _rosenbrock.fd_jacobian(f_of(p, d), 0.0, z, sparsity)
        return f0 + jnp.sum(J, axis=1)  # every entry used: nothing is dead code

    def inv(p, d, z):
        J = jnp.diag(z) + 1e-3  # a dense 20 x 20 W with the state on its diagonal
        return jnp.sum(jnp.linalg.inv(jnp.eye(z.shape[0]) / (h * gamma) - J), axis=1)

    Wi = jax.random.normal(jax.random.PRNGKey(4), (batch, z0.shape[1], z0.shape[1]))

    @jax.jit
    def matvec(z, plant_p):
        def body(_, zz):
            return zz + 1e-300 * jnp.einsum("bij,bj->bi", Wi, zz)

        return jax.lax.fori_loop(0, iters, body, z)

    fns = {"vector_field": loop(vf), "fd_jacobian": loop(jac), "inverse": loop(inv), "matvec": matvec}
    tm = _wp.interleaved({k: (lambda f=f: jax.block_until_ready(f(z0, st.plant))) for k, f in fns.items()}, rounds=rounds)
    out = {k: v["median_s"] / (iters * batch) for k, v in tm.items()}
    out["n_colors"] = int(sparsity.n_colors)
    out["n_states"] = int(z0.shape[1])
    return out


def valve_block(params, batch: int, rounds: int, which: int = 0) -> dict:
    """One valve alone (load valve ``which``: 0 small, 1 big; its i, v, x, 3 states), one PWM
    pulse per 5 ms with a uniform random switch-off instant in [0.2, 5] ms, the chamber held at
    3 bar, nominal parameters (compile-time constants): the solver steps of its transient and
    the per-lane cost of a step, vmapped over ``batch`` pulses, with the env's solver (FD
    Jacobian) and tolerance on the 3-state error norm. An estimate of what a scheme that
    integrated each valve block apart from the chamber/piston block (multirate, waveform
    relaxation) would pay per valve with these steps."""
    p = params.plant
    model = M0(params=p, smoothing=params.smoothing)
    vscale = jnp.asarray(np.asarray(M0.state_scale)[:3])  # M0's scale of (i, v, x)
    cfg = params.config
    p_ch = 3e5

    def one(t_off):
        def step_rhs(t_start, t_stop):
            md = jnp.where(t_start < t_off, 1.0, 0.0)  # the input held on the step (PWM on, then off)

            def f(t, z):
                return model.valve_block_rates(which, z * vscale, md, p_ch) / vscale  # p_sup -> p_ch

            return f

        res = _fused.integrate(
            step_rhs, jnp.zeros(3), 0.0, TS, jnp.array([TS]), jnp.array([t_off]), rtol=cfg.rtol, atol=cfg.atol,
            dt0=cfg.dt0, pcoeff=cfg.pcoeff, icoeff=cfg.icoeff, max_steps=4096, solver=cfg.solver,
            autonomous=True,
        )  # fmt: skip
        return res.num_steps, res.result

    run = jax.jit(jax.vmap(one))
    t_off = jax.random.uniform(jax.random.PRNGKey(5 + which), (batch,), minval=0.2e-3, maxval=TS)
    n, code = jax.block_until_ready(run(t_off))
    n = np.asarray(n)
    tm = _wp.interleaved({"valve": lambda: jax.block_until_ready(run(t_off))}, rounds=rounds)["valve"]
    return dict(steps_mean=float(n.mean()), steps_max=int(n.max()), failures=int(np.sum(np.asarray(code) != 0)),
                median_s=tm["median_s"], per_lane_iteration_s=tm["median_s"] / (batch * n.max()))  # fmt: skip


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=10, help="env steps per timed rollout")
    ap.add_argument("--iters", type=int, default=200, help="iterations per timed part loop")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    core = ClutchCore(model="m0", integrator="adaptive")  # the monolithic solve's ceiling
    params = core.default_params()
    tab = params.config.solver.tableau
    s = int(tab.A.shape[0])
    print(f"parts at batch {args.batch} ...", flush=True)
    parts = part_costs(core, params, args.batch, args.iters, args.rounds)
    print({k: f"{v:.3g}" for k, v in parts.items()}, flush=True)
    print(f"one valve alone at batch {args.batch} ...", flush=True)
    vbs = [valve_block(params, args.batch, args.rounds, which) for which in (0, 1)]
    print(vbs, flush=True)
    print(f"env at batch {args.batch}, {args.steps} steps ...", flush=True)
    env = env_pieces(core, params, args.batch, args.steps, args.rounds)
    evals = 1 + parts["n_colors"] + (s - 1)
    # the evaluations of a step: the batched 1 + n_colours of the FD Jacobian (cheaper per
    # evaluation than one alone: a wider kernel) and the s - 1 further stages
    per_step_f = parts["fd_jacobian"] + (s - 1) * parts["vector_field"]
    per_step_parts = parts["fd_jacobian"] + parts["inverse"] + (s - 1) * parts["vector_field"] + s * parts["matvec"]
    n_mean, n_slow = env["solver_steps_mean"], env["solver_steps_slowest_lane"]
    measured = env["step"]["per_s"]
    per_iter = 1.0 / (measured * n_slow)  # s per lane and loop iteration, against the slowest lane
    ceil_f = 1.0 / (n_mean * per_step_f)
    ceil_parts = 1.0 / (n_mean * per_step_parts)
    budget = 1.0 / (TARGET * n_mean)  # s per solver step and lane that the target leaves
    # a split scheme pays at least the transients of the valves that switch: under uniform random
    # duties the two valves of the direction kept by the IC1 projection pulse in every interval
    cost_split = sum(v["steps_mean"] * v["per_lane_iteration_s"] for v in vbs)  # one small + one big valve
    ceil_split = 1.0 / cost_split
    payload = dict(machine=machine(), batch=args.batch, env_steps=args.steps, solver=params.config.solver_name,
                   rtol=float(params.config.rtol), stages=s, evals_per_step=evals, parts=parts, env=env,
                   per_step_vector_field_s=per_step_f, per_step_parts_s=per_step_parts,
                   measured_per_lane_iteration_s=per_iter, ceiling_vector_field=ceil_f, ceiling_parts=ceil_parts,
                   measured_env_steps_per_s=measured, target=TARGET, target_budget_per_step_s=budget,
                   valve_blocks=dict(small=vbs[0], big=vbs[1]), estimate_split_valves=ceil_split,
                   iters=args.iters, rounds=args.rounds,
                   reset_share=env["reset"]["median_s"] / env["step"]["median_s"])  # fmt: skip
    us = 1e6
    table = f"""# Where the M0 env's time goes (bench/m0_env_bound.py)

Machine: {payload['machine']['cpu']}, {payload['machine']['cores']} cores, load {payload['machine']['load_avg_1min']}, {payload['machine']['date']}.
`ClutchM0-v0` core (metered M0, {parts['n_states']} states, {params.config.solver_name} at rtol = atol = {params.config.rtol:g}),
batch {args.batch}, {args.steps} env steps of uniform random duties per timed rollout (after {args.steps} untimed ones from rest),
medians of {args.rounds} interleaved rounds.

| env piece | median [s] | env steps/s |
|---|---|---|
| `vmap(step)` (transition + auto-reset) | {env['step']['median_s']:.3f} | {env['step']['per_s']:.0f} |
| `vmap(transition)` | {env['transition']['median_s']:.3f} | {env['transition']['per_s']:.0f} |
| `vmap(reset)` | {env['reset']['median_s']:.4f} | {env['reset']['per_s']:.3g} |

Solver steps per env step: {n_mean:.1f} on average, {n_slow:.1f} for the slowest lane (what the vmapped loop waits for).

| part of one solver step, per lane at batch {args.batch} | us |
|---|---|
| one vector-field evaluation | {parts['vector_field'] * us:.2f} |
| coloured FD Jacobian (1 + {parts['n_colors']} evaluations) | {parts['fd_jacobian'] * us:.2f} |
| inverse of W ({parts['n_states']} x {parts['n_states']}) | {parts['inverse'] * us:.2f} |
| one W^-1 matvec | {parts['matvec'] * us:.3f} |
| the evaluations of a step (Jacobian + {s - 1} stages: {evals}) | {per_step_f * us:.1f} |
| sum of the parts for a step (+ inverse, {s} matvecs) | {per_step_parts * us:.1f} |
| measured per lane and loop iteration (env, slowest lane) | {per_iter * us:.1f} |
| **what the target leaves per solver step** ({TARGET:.0e} env steps/s x {n_mean:.0f} steps) | **{budget * us:.2f}** |

| ceiling on env steps/s at batch {args.batch} | env steps/s | vs target {TARGET:.0e} |
|---|---|---|
| (a) estimate: the vector-field evaluations alone, mean step count | {ceil_f:.0f} | {ceil_f / TARGET:.2f}x |
| (b) estimate: the parts timed alone, mean step count (alone they may cost more than in the loop) | {ceil_parts:.0f} | {ceil_parts / TARGET:.2f}x |
| (c) measured env | {measured:.0f} | {measured / TARGET:.3f}x |
| (d) estimate for a split scheme: the two pulsing valves' own steps alone | {ceil_split:.0f} | {ceil_split / TARGET:.2f}x |

(d): one valve alone (3 states, the chamber held at 3 bar, one pulse with a random switch-off
instant) takes {vbs[0]['steps_mean']:.1f} (small) / {vbs[1]['steps_mean']:.1f} (big) steps per 5 ms on average
({vbs[0]['steps_max']} / {vbs[1]['steps_max']} at most; failures {vbs[0]['failures'] + vbs[1]['failures']}) at {vbs[0]['per_lane_iteration_s'] * us:.2f} / {vbs[1]['per_lane_iteration_s'] * us:.2f} us per lane and step
at batch {args.batch}, against {n_mean:.1f} for the whole plant: the valve transients set the step count.
A scheme that integrated the valve blocks apart from the chamber/piston block would pay this
for the two valves that switch in each interval (one small, one big), before the chamber/piston
block, the coupling and the lockstep waste. An estimate, not a bound: it assumes the env's
Rodas5P with an FD Jacobian at the same tolerance, on a 3-state error norm (in the 20-state
norm the valve errors are diluted); an analytic 3 x 3 Jacobian or another method could be cheaper.

The reset costs {100 * payload['reset_share']:.1f} % of an env step. (a) and (b) leave out the lockstep
waste (slowest lane / mean = {n_slow / n_mean:.2f}), the step-size control, the saving and the set-up;
(a) also the linear algebra; both use the costs of the parts timed alone. With ~{n_mean:.0f} steps per
5 ms the target leaves {budget * us:.2f} us per solver step and lane, {budget / parts['vector_field']:.1f}x the cost of one
vector-field evaluation ({parts['vector_field'] * us:.2f} us), against {per_step_f * us:.1f} us for the {evals} evaluations of a
Rodas5P step ({per_step_f / budget:.0f}x over): out of reach on this CPU with steps of this kind; a scheme
would need steps of about one evaluation each, or far fewer steps per interval.
"""
    write("m0_env_bound", payload, table)
    return payload


if __name__ == "__main__":
    main()

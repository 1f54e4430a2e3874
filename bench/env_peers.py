"""The M0 env against the loop a user would otherwise write: CVODES over 5 ms PWM intervals.

    python bench/env_peers.py [--rounds 3] [--steps 100] [--batches 64 256 1024] [--accuracy-steps 40]

Throughput, one process, every round running each contender once in turn (so that they share the
machine's load of that moment; the ratio is the median of the per-round ratios):

* the peer: `peers.CvodesEnvLoop` (CasADi CVODES, rtol = atol = 1e-4 on the scaled states as in
  the env, re-initialised at every switch-off instant) stepping ``--steps`` intervals of random
  duties in [0, 1]^4 with the IC1 projection;
* ``gymnasium.make("epcjax/ClutchM0-v0")`` stepped one interval at a time, the same duties;
* ``gymnasium.make_vec("epcjax/ClutchM0-v0", num_envs=N, vectorization_mode="vector_entry_point")``
  for each N of ``--batches``, random duties, N env steps per call.

The envs run their defaults (the split scheme at rtol = atol = 1e-4, auto-reset; the reset's cost is
in the figures as in any training loop). Accuracy: ``--accuracy-steps`` intervals of random duties
from the env's initial state, the env and the CVODES loop at 1e-4 against CVODES at 1e-9 (x_pst and
p_ch at every interval end). Targets (issue "the M0 environment ten times ahead of a CVODES loop"):
make_vec at batch >= 256 at least 10x the loop, a single env at least 1x. Writes
bench/results/env_peers.{json,md}.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import numpy as np

import peers
from _common import machine, write

ENV_ID = "epcjax/ClutchM0-v0"


def cvodes_rate(loop: peers.CvodesEnvLoop, y0, duties) -> float:
    y = np.asarray(y0, float)
    t = time.perf_counter()
    for d in duties:
        y = loop.step(y, d)
    return len(duties) / (time.perf_counter() - t)


def single_rate(env, duties) -> float:
    t = time.perf_counter()
    for d in duties:
        _, _, te, tr, _ = env.step(d)
        if te or tr:
            env.reset()
    return len(duties) / (time.perf_counter() - t)


def vector_rate(env, actions) -> float:
    t = time.perf_counter()
    for a in actions:
        env.step(a)
    return actions.shape[0] * actions.shape[1] / (time.perf_counter() - t)


def _loop_outputs(loop: peers.CvodesEnvLoop, y0, duties) -> np.ndarray:
    """(x_pst [m], p_ch [Pa]) at each interval end of ``loop`` stepped from ``y0`` through ``duties``."""
    y, out = np.asarray(y0, float), []
    for d in duties:
        y = loop.step(y, d)
        out.append((y[15], y[13]))
    return np.asarray(out)


def _worst(e: list, got: np.ndarray, ref: np.ndarray) -> None:
    """Raise the running maxima ``e`` [x_pst, p_ch] to the errors of ``got`` against ``ref``
    (both (steps, 2): x_pst [m], p_ch [Pa])."""
    e[:] = np.maximum(e, np.max(np.abs(got - ref), axis=0)).tolist()


def accuracy(n_steps: int, seeds: list[int], cvodes_tols: list[float], env_tols: list[float]) -> dict:
    """Each env tolerance and each CVODES loop tolerance against CVODES at 1e-9, over ``n_steps``
    intervals of random duties from the env's initial state of each seed: max |error| of x_pst
    and p_ch at the interval ends."""
    import gymnasium as gym

    from epcjax.solvers import interval_config

    err = {_accuracy_key(k, t): [0.0, 0.0] for k, tols in (("env", env_tols), ("cvodes", cvodes_tols)) for t in tols}
    ranges = []
    for seed in seeds:
        duties = np.random.default_rng(1000 + seed).uniform(0.0, 1.0, (n_steps, 4))
        env = gym.make(ENV_ID, episode_steps=n_steps + 10)
        env.reset(seed=seed)
        y0 = np.asarray(env.unwrapped.state.y)[:16]
        ref = _loop_outputs(peers.CvodesEnvLoop(rtol=1e-9, atol=1e-9), y0, duties)
        ranges.append((ref[:, 0].min(), ref[:, 0].max(), ref[:, 1].min(), ref[:, 1].max()))
        for tol in env_tols:
            env = gym.make(ENV_ID, episode_steps=n_steps + 10, config=interval_config(stiff=True, tol=tol))
            env.reset(seed=seed)
            got = np.asarray([(float(i["x_pst"]), float(i["p_ch"])) for i in (env.step(d)[4] for d in duties)])
            _worst(err[_accuracy_key("env", tol)], got, ref)
        for tol in cvodes_tols:
            _worst(err[_accuracy_key("cvodes", tol)], _loop_outputs(peers.CvodesEnvLoop(rtol=tol, atol=tol), y0, duties),
                   ref)  # fmt: skip
    rg = np.asarray(ranges)
    return {"steps": n_steps, "seeds": seeds,
            "x_pst_max_um": {k: float(v[0] * 1e6) for k, v in err.items()},
            "p_ch_max_pa": {k: float(v[1]) for k, v in err.items()},
            "x_pst_range_mm": [float(rg[:, 0].min() * 1e3), float(rg[:, 1].max() * 1e3)],
            "p_ch_range_bar": [float(rg[:, 2].min() / 1e5), float(rg[:, 3].max() / 1e5)]}  # fmt: skip


def parts(n: int, seed: int, rounds: int = 7) -> dict:
    """Where a make_vec step's time goes at batch ``n``: the whole vector step (the split scheme on
    its work queues, the env's default) against the split interval alone (vmapped over the same
    states, duties and per-lane plant parameters, as the env runs it) on the work queues and with
    the vmapped loops (``queue=None``, each loop running until its slowest lane is done), the
    latter also with one plant shared by every lane (the cost of the per-lane parameters); the
    step without its plant interval; the valve and the chamber queue apart; and the solver steps
    per lane of the valve and chamber blocks (the same on both paths)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import _wp  # imports epcjax: lazily, as main does
    from envs.actions import pwm_command
    from envs.vector import ClutchVectorEnv, vector_step
    from epcjax.solvers import _waveform, split_interval

    rng = np.random.default_rng(seed)
    env = ClutchVectorEnv(num_envs=n, model="m0")
    env.reset(seed=seed)
    for _ in range(5):
        env.step(rng.uniform(0, 1, (n, 4)))
    state, acts = env.state, rng.uniform(0, 1, (n, 4))
    plant = env.core.plant_model(jax.tree_util.tree_map(lambda x: x[0], state.plant), env.params.smoothing)
    duty = np.stack([peers.project_ic1(a) for a in acts])
    cmd = pwm_command(jnp.asarray(duty))

    def one(y, on, t_off):
        y1, fine = split_interval(plant, on, t_off, y, peers.TS, config=env.params.config, meters=True)
        return y1, fine["valve_steps"], fine["chamber_steps"]

    def own(queue):  # as the env runs it: each lane its own plant parameters
        def f(plant_p, y, on, t_off):
            m = env.core.plant_model(plant_p, env.params.smoothing)
            return split_interval(m, on, t_off, y, peers.TS, config=env.params.config, meters=True, queue=queue)[0]

        return jax.jit(jax.vmap(f))

    split = jax.jit(jax.vmap(one))
    split_own, split_queue = own(None), own(env.core.queue)
    out = jax.block_until_ready(split(state.y, cmd.on, cmd.t_off))
    for f in (split_own, split_queue):
        jax.block_until_ready(f(state.plant, state.y, cmd.on, cmd.t_off))

    def env_step():
        env._state = state
        return env.step(acts)[0]

    # everything of the step but the plant interval: the same jitted vector step of a core whose
    # interval leaves the state as it is (decode, sensor, reward, observation, auto-reset, transfer)
    class NoInterval(type(env.core)):
        def _advance(self, metered, inputs, cmd, y, t0, params):
            return y, jnp.int32(0), jnp.int32(0), y[None]

    rest = vector_step(NoInterval(**{f.name: getattr(env.core, f.name) for f in dataclasses.fields(env.core)}))
    hold = np.zeros(n, bool)
    actions = env._actions(acts)
    jax.block_until_ready(rest(env._keys, state, actions, env.params, hold))
    # the split interval's two queues timed apart (a profile of `_waveform._batch`'s halves)
    spec = _waveform.interval_spec(env.params.config, 1, True, _waveform.GRID, 1, env.core.queue)
    Ts = jnp.full(n, peers.TS)
    tgs = Ts[:, None] * jnp.arange(spec.G + 1) / spec.G

    def model_of(plant_p):  # as `split_interval` under vmap: the lanes' fast models built once, outside the queues
        fast = jax.vmap(lambda p: env.core.plant_model(p, env.params.smoothing).for_fast_loop())(plant_p)
        dyn, static = eqx.partition(fast, eqx.is_array)
        return lambda b: eqx.combine(jax.tree_util.tree_map(lambda x: x[b], dyn), static)

    @jax.jit
    def valves(plant_p, y, on, t_off):
        p_ch = jnp.broadcast_to(y[:, 3 * plant.n_valves + plant.chamber_pressure_index, None], tgs.shape)
        return _waveform.valve_queue(spec, model_of(plant_p), on, t_off, y, Ts, tgs, p_ch, True)

    chamber = jax.jit(lambda plant_p, y, ys_v, nv: _waveform.chamber_queue(spec, model_of(plant_p), y, tgs, ys_v, nv))
    ys_v, _, nv, _ = jax.block_until_ready(valves(state.plant, state.y, cmd.on, cmd.t_off))
    jax.block_until_ready(chamber(state.plant, state.y, ys_v, nv))

    # round-robin (one call of each per round), so that the machine's load affects every part alike
    tm = _wp.interleaved({
        "env": env_step,
        "rest": lambda: jax.block_until_ready(rest(env._keys, state, actions, env.params, hold)),
        "queue": lambda: jax.block_until_ready(split_queue(state.plant, state.y, cmd.on, cmd.t_off)),
        "valves": lambda: jax.block_until_ready(valves(state.plant, state.y, cmd.on, cmd.t_off)),
        "chamber": lambda: jax.block_until_ready(chamber(state.plant, state.y, ys_v, nv)),
        "split": lambda: jax.block_until_ready(split_own(state.plant, state.y, cmd.on, cmd.t_off)),
        "one": lambda: jax.block_until_ready(split(state.y, cmd.on, cmd.t_off)),
    }, rounds=rounds)  # fmt: skip
    t_env, t_rest, t_queue, t_valves, t_chamber, t_split, t_one = (
        tm[k]["median_s"] for k in ("env", "rest", "queue", "valves", "chamber", "split", "one"))
    vs, cs = np.asarray(out[1]), np.asarray(out[2])
    return {"batch": n, "queue": env.core.queue, "env_step_s": t_env, "split_queue_s": t_queue,
            "split_share": t_queue / t_env, "split_s": t_split, "queue_speedup": t_split / t_queue,
            "split_one_plant_s": t_one, "rest_s": t_rest, "valve_queue_s": t_valves, "chamber_queue_s": t_chamber,
            "valve_block_step_us": 1e6 * t_valves / float(vs.sum()),
            "chamber_block_step_us": 1e6 * t_chamber / float(cs.sum()),
            "valve_steps_mean": float(vs.mean()), "valve_steps_max": int(vs.max()),
            "chamber_steps_mean": float(cs.mean()), "chamber_steps_max": int(cs.max())}  # fmt: skip


def main(argv=None) -> dict:
    import gymnasium as gym

    import epcjax  # noqa: F401  (registers the env ids, float64)
    from epcjax.solvers import interval_config

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=100, help="intervals per round for the loop and the single env")
    ap.add_argument("--batches", type=int, nargs="+", default=[64, 256, 1024])
    ap.add_argument("--calls", type=int, default=4, help="make_vec steps per round and batch")
    ap.add_argument("--cvodes-tols", type=float, nargs="+", default=[1e-4, 1e-5, 1e-6])
    ap.add_argument("--loose-tol", type=float, default=1e-3,
                    help="also run the single env and make_vec at 256 at this tolerance (0: not)")
    ap.add_argument("--accuracy-steps", type=int, default=40)
    ap.add_argument("--accuracy-seeds", type=int, default=3)
    ap.add_argument("--parts-batch", type=int, default=256, help="where the time goes at this batch (0: skip)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    env_tols = [1e-4] + ([args.loose_tol] if args.loose_tol else [])

    # contenders: (key, kind, batch, tolerance, object)
    cont = []
    for tol in args.cvodes_tols:
        cont.append((f"cvodes@{tol:g}", "cvodes", 1, tol, peers.CvodesEnvLoop(rtol=tol, atol=tol)))
    for tol in env_tols:
        env = gym.make(ENV_ID, config=interval_config(stiff=True, tol=tol))
        env.reset(seed=args.seed)
        cont.append((f"single@{tol:g}", "single", 1, tol, env))
    for n in args.batches:
        for tol in env_tols if n == 256 else [1e-4]:
            # the default (the split scheme's work queues, `ClutchVectorEnv`), and at 256 the vmapped loops beside it
            for queue in ("default", None) if (n == 256 and tol == 1e-4) else ("default",):
                kw = {} if queue == "default" else {"queue": queue}
                v = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point",
                                 config=interval_config(stiff=True, tol=tol), **kw)  # fmt: skip
                v.reset(seed=args.seed)
                cont.append((f"vec{n}{'' if queue == 'default' else '-noqueue'}@{tol:g}", "vec", n, tol, v))
    y0 = np.asarray(next(c[4] for c in cont if c[1] == "single").unwrapped.state.y)[:16]  # the loop's start

    def rate(kind, obj, n, duties):
        if kind == "cvodes":
            return cvodes_rate(obj, y0, duties)
        if kind == "single":
            return single_rate(obj, duties)
        return vector_rate(obj, rng.uniform(0, 1, (args.calls, n, 4)))

    for key, kind, n, tol, obj in cont:  # compile / warm up before the clock starts
        if kind == "vec":
            vector_rate(obj, rng.uniform(0, 1, (1, n, 4)))
        else:
            rate(kind, obj, n, rng.uniform(0, 1, (3, 4)))
    base = f"cvodes@{args.cvodes_tols[0]:g}"
    rates = {c[0]: [] for c in cont}
    for rnd in range(args.rounds):
        duties = rng.uniform(0, 1, (args.steps, 4))
        for key, kind, n, tol, obj in cont:
            rates[key].append(rate(kind, obj, n, duties))
        print(f"round {rnd + 1}/{args.rounds}:", {k: round(v[-1], 1) for k, v in rates.items()}, flush=True)
    acc = accuracy(args.accuracy_steps, list(range(args.accuracy_seeds)), args.cvodes_tols, env_tols)
    where = parts(args.parts_batch, args.seed) if args.parts_batch else None
    rows = []
    for key, kind, n, tol, obj in cont:
        vals = rates[key]
        ratios = [v / c for v, c in zip(vals, rates[base])]
        rows.append({"run": key, "kind": kind, "batch": n, "tol": tol, "env_steps_per_s": statistics.median(vals),
                     "queue": kind == "vec" and obj.unwrapped.core.queue is not None,
                     "rates": vals, "ratio_vs_cvodes": statistics.median(ratios), "ratios": ratios,
                     "x_pst_max_um": acc["x_pst_max_um"][_accuracy_key(kind, tol)],
                     "p_ch_max_pa": acc["p_ch_max_pa"][_accuracy_key(kind, tol)]})  # fmt: skip
    # the loosest CVODES tolerance at least as accurate as the env's default (x_pst and p_ch)
    e_x, e_p = acc["x_pst_max_um"]["env@0.0001"], acc["p_ch_max_pa"]["env@0.0001"]
    matched = next((f"cvodes@{t:g}" for t in sorted(args.cvodes_tols, reverse=True)
                    if acc["x_pst_max_um"][f"cvodes@{t:g}"] <= e_x and acc["p_ch_max_pa"][f"cvodes@{t:g}"] <= e_p), None)  # fmt: skip
    for r in rows:
        if matched:
            r["ratio_vs_matched_cvodes"] = statistics.median([v / c for v, c in zip(r["rates"], rates[matched])])
    targets = {}
    for r in rows:
        if r["tol"] != 1e-4:
            continue
        if r["kind"] == "single":
            targets[f"a single M0 env >= 1x the CVODES env loop at {args.cvodes_tols[0]:g}"] = r["ratio_vs_cvodes"] >= 1.0
        elif r["kind"] == "vec" and r["batch"] >= 256 and "noqueue" not in r["run"]:
            targets[f"make_vec at batch {r['batch']} >= 10x the CVODES env loop at {args.cvodes_tols[0]:g}"] = (
                r["ratio_vs_cvodes"] >= 10.0)  # fmt: skip
    calls = next(c[4].calls for c in cont if c[0] == base)
    payload = {"machine": machine(), "args": vars(args), "rows": rows, "accuracy": acc, "targets": targets,
               "base": base, "matched_cvodes": matched, "parts": where,
               "cvodes_calls_per_step": calls / (args.rounds * args.steps + 3)}  # fmt: skip
    write("env_peers", payload, render(payload))
    return payload


def _accuracy_key(kind: str, tol: float) -> str:
    """The row of `accuracy` a contender's errors are in (every env at one tolerance shares one)."""
    return f"{'cvodes' if kind == 'cvodes' else 'env'}@{tol:g}"


def _label(r: dict) -> str:
    if r["kind"] == "cvodes":
        return f"CVODES env loop (CasADi), rtol = atol {r['tol']:g}"
    if r["kind"] == "single":
        return f"gymnasium.make, one env, {r['tol']:g}"
    how = "" if r.get("queue") or r["kind"] != "vec" else ", queue=None (vmapped loops)"
    return f"gymnasium.make_vec, {r['batch']} envs, {r['tol']:g}{how}"


def render(p: dict) -> str:
    mm, a = p["machine"], p["accuracy"]
    matched = p["matched_cvodes"]
    L = [f"The M0 env against a CVODES env loop ({p['args']['rounds']} rounds, each contender once per round; "
         f"{mm['cpu']}, {mm['cores']} cores (shared), load {mm['load_avg_1min']}, {mm['date']}). "
         "`python bench/env_peers.py`", "",
         f"Errors: max over {len(a['seeds'])} runs of {a['steps']} intervals of random duties from the env's initial "
         f"state, at the interval ends, against CVODES at 1e-9 (x_pst {a['x_pst_range_mm'][0]:.2f}.."
         f"{a['x_pst_range_mm'][1]:.2f} mm, p_ch {a['p_ch_range_bar'][0]:.2f}..{a['p_ch_range_bar'][1]:.2f} bar). "
         f"Ratios: medians of the per-round ratios against the CVODES loop at {p['base'].split('@')[1]} (the yardstick)"
         + (f" and against the loosest CVODES loop at least as accurate as the env's default ({matched})." if matched
            else "; no CVODES tolerance run was as accurate as the env's default."), "",
         "| run | env steps/s | x_pst error [um] | p_ch error [Pa] | x CVODES 1e-4 | x CVODES at the env's accuracy |",
         "|---|---|---|---|---|---|"]  # fmt: skip
    for r in p["rows"]:
        m = r.get("ratio_vs_matched_cvodes")
        L.append(f"| {_label(r)} | {r['env_steps_per_s']:.0f} | {r['x_pst_max_um']:.2f} | {r['p_ch_max_pa']:.0f} | "
                 f"{r['ratio_vs_cvodes']:.2f} | {'-' if m is None else f'{m:.2f}'} |")  # fmt: skip
    L += ["", f"CVODES calls per interval: {p['cvodes_calls_per_step']:.2f}.", ""]
    w = p.get("parts")
    if w:
        lock_v = w["valve_steps_max"] / w["valve_steps_mean"]
        lock_c = w["chamber_steps_max"] / w["chamber_steps_mean"]
        L += [f"Where a make_vec step's time goes at batch {w['batch']}: the step {w['env_step_s'] * 1e3:.0f} ms, of "
              f"which the split interval (the same states, duties and per-lane plant parameters, on the work queues "
              f"of {w['queue']:g} lane per env) {w['split_queue_s'] * 1e3:.0f} ms ({100 * w['split_share']:.0f} %). The "
              f"same interval with the vmapped loops (queue=None) {w['split_s'] * 1e3:.0f} ms "
              f"({w['queue_speedup']:.2f}x the queues' time; with one plant shared by the lanes "
              f"{w['split_one_plant_s'] * 1e3:.0f} ms). Solver steps per block (the same on both paths): valve blocks "
              f"{w['valve_steps_mean']:.1f} on average, {w['valve_steps_max']} for the slowest of {4 * w['batch']} "
              f"({lock_v:.1f}x); chamber blocks {w['chamber_steps_mean']:.1f} / {w['chamber_steps_max']} "
              f"({lock_c:.1f}x): the vmapped loops make every block pay the slowest one's steps, the queues do not.",
              "",
              f"Per part (each timed alone, round-robin with the others, same states): everything of the step but "
              f"the plant interval (a core whose interval leaves the state unchanged: decode, sensor, reward, "
              f"observation, auto-reset, transfer) "
              f"{w['rest_s'] * 1e3:.1f} ms ({100 * w['rest_s'] / w['env_step_s']:.0f} % of the step); the valve queue "
              f"{w['valve_queue_s'] * 1e3:.0f} ms, {w['valve_block_step_us']:.2f} us per valve-block step; the chamber "
              f"queue {w['chamber_queue_s'] * 1e3:.0f} ms, {w['chamber_block_step_us']:.1f} us per chamber-block step "
              f"(wall time over the steps all blocks of the batch take).", ""]  # fmt: skip
    L += [f"- {k}: {'met' if v else 'NOT met'}" for k, v in p["targets"].items()] + [""]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()

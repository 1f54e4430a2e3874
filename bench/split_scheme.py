"""The split scheme for M0's 5 ms control steps (`epcjax.solvers._waveform`, the M0 env's default) against the
monolithic solve: speed and accuracy per interval, and accuracy over env rollouts.

    python bench/split_scheme.py [--batch 1024] [--rollout-batch 32] [--rollout-steps 40]

Why: `m0_env_bound.py` shows that the valve transients set M0's step count and that with 16
evaluations of the 20-state right-hand side per Rodas5P step the monolithic solve cannot go
much beyond ~1,100 env steps/s on this CPU. `epcjax.solvers._waveform.split_interval` integrates the four
valve blocks apart from the chamber/piston block (block Jacobi waveform relaxation; its
docstring). Measured here, side by side in one process:

1. **one interval** on ``--batch`` lanes: start states from the env (`envs.core.ClutchCore`, M0,
   after 10 random-duty steps), one interval of uniform random duties projected onto IC1 by
   the env's own action decoding; the monolithic `epcjax.solve` at the env's tolerance
   (Rodas5P, rtol = atol = 1e-4) against the split scheme (1 and 2 sweeps; Rodas5P and
   ROS34PW2), all against the monolithic solve at 1e-9; plant steps per second (bare plant, no
   meters, no env work), medians of ``--rounds`` interleaved rounds;
2. **env rollouts** (``--rollout-steps`` transitions of uniform random actions on
   ``--rollout-batch`` envs, same keys and actions for all): ``integrator="split"`` and
   ``"adaptive"`` at the env's 1e-4, and the split at 1e-6 (its splitting error), against
   ``"adaptive"`` at 1e-9: the piston stroke on the 1 ms grid, p_ch, rewards and the metered air.

Writes bench/results/split_scheme.json and .md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import _wp
from _common import machine, write

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from envs.core import TS, ClutchCore  # noqa: E402

import epcjax  # noqa: E402
from epcjax.control.loop import ValveCommand  # noqa: E402
from epcjax.solvers._waveform import split_interval  # noqa: E402

TOL = 1e-4  # the env's M0 tolerance (envs.core.fast_config)


def cfg(tol: float, solver: str = "rodas5p") -> epcjax.SolverConfig:
    return epcjax.SolverConfig(solver=solver, rtol=tol, atol=tol, dt0=1e-6, max_steps=100_000)


def start_states(batch: int):
    """(y0 (batch, 16), on (batch, 4), t_off (batch, 4)): env states after 10 random-duty steps
    and one interval of random duties (the env's decoding: IC1 projection, 1 us resolution)."""
    core = ClutchCore(model="m0")
    params = core.default_params()
    _, st = jax.vmap(core.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), batch), params)
    lo, hi = jnp.asarray(core.action_low), jnp.asarray(core.action_high)

    @jax.jit
    def warm(st, key):
        def body(s, k):
            ka, ks = jax.random.split(k)
            a = lo + (hi - lo) * jax.random.uniform(ka, (batch, 4))
            return jax.vmap(core.transition, in_axes=(0, 0, 0, None))(jax.random.split(ks, batch), s, a, params)[1], None

        return jax.lax.scan(body, st, jax.random.split(key, 10))[0]

    st = warm(st, jax.random.PRNGKey(1))
    a = jax.random.uniform(jax.random.PRNGKey(7), (batch, 4))
    cmd = jax.vmap(lambda aa: core.decode_action(aa, {}, params.plant)[1])(a)
    return st.y[:, :16], cmd.on, cmd.t_off


def interval_rows(batch: int, rounds: int) -> tuple[list[dict], int]:
    model = epcjax.make_model("m0")
    scale = np.asarray(model.state_scale)
    y0, on, t_off = start_states(batch)

    def mono(y, o, t, c):
        tr = epcjax.solve(model, ValveCommand(on=o, t_off=t).to_schedule(0.0, TS), y, TS, t0=0.0, n_save=2,
                          config=c, throw=False)  # fmt: skip
        return tr.y_final, tr.num_steps, tr.result_code

    f_mono = jax.jit(jax.vmap(mono, in_axes=(0, 0, 0, None)))
    y_ref, _, c_ref = f_mono(y0, on, t_off, cfg(1e-9))
    y_ref = np.asarray(y_ref)
    ref_failures = int(np.sum(np.asarray(c_ref) != 0))
    schemes = {"monolithic": ("mono", 1, "rodas5p"), "split, 1 sweep": ("split", 1, "rodas5p"),
               "split, 2 sweeps": ("split", 2, "rodas5p"), "split, 1 sweep, ROS34PW2": ("split", 1, "ros34pw2")}  # fmt: skip
    fns = {}
    for name, (kind, sweeps, solver) in schemes.items():
        c = cfg(TOL, solver)
        if kind == "mono":
            fns[name] = lambda c=c: f_mono(y0, on, t_off, c)
        else:
            f = jax.jit(jax.vmap(lambda y, o, t, c, s=sweeps: split_interval(model, o, t, y, TS, config=c, sweeps=s),
                                 in_axes=(0, 0, 0, None)))  # fmt: skip
            fns[name] = lambda f=f, c=c: f(y0, on, t_off, c)
    outs = {k: jax.block_until_ready(f()) for k, f in fns.items()}
    tm = _wp.interleaved({k: (lambda f=f: jax.block_until_ready(f())) for k, f in fns.items()}, rounds=rounds)
    rows = []
    for k, out in outs.items():
        y1 = out[0]
        e = np.abs(np.asarray(y1) - y_ref) / scale
        row = dict(scheme=k, median_s=tm[k]["median_s"], plant_steps_per_s=batch / tm[k]["median_s"],
                   max_scaled_error=float(e.max()), rms_scaled_error=float(np.sqrt((e**2).mean())),
                   max_scaled_error_valves=float(e[:, :12].max()),
                   max_error_chamber=[float(v) for v in e[:, 12:].max(axis=0)])  # fmt: skip
        if k == "monolithic":
            row.update(steps_mean=float(np.mean(out[1])), steps_max=int(np.max(out[1])),
                       failures=int(np.sum(np.asarray(out[2]) != 0)))  # fmt: skip
        else:
            fine = out[1]
            row.update(valve_steps_mean=float(np.mean(fine["valve_steps"])), valve_steps_max=int(np.max(fine["valve_steps"])),
                       chamber_steps_mean=float(np.mean(fine["chamber_steps"])),
                       chamber_steps_max=int(np.max(fine["chamber_steps"])),
                       failures=int(np.sum(np.asarray(fine["result_code"]) != 0)))  # fmt: skip
        rows.append(row)
        print(row, flush=True)
    return rows, ref_failures


def rollout_rows(batch: int, n_steps: int, rounds: int) -> tuple[list[dict], dict]:
    keys = jax.random.split(jax.random.PRNGKey(3), batch)
    runs = {"reference (adaptive, 1e-9)": ("adaptive", 1e-9), "split, 1e-4 (the default)": ("split", TOL),
            "adaptive, 1e-4": ("adaptive", TOL), "split, 1e-6": ("split", 1e-6)}  # fmt: skip
    res, fns = {}, {}
    for name, (integ, tol) in runs.items():
        core = ClutchCore(model="m0", integrator=integ, n_sub=5)
        params = core.default_params().replace(config=cfg(tol))
        lo, hi = jnp.asarray(core.action_low), jnp.asarray(core.action_high)
        acts = lo + (hi - lo) * jax.random.uniform(jax.random.PRNGKey(4), (n_steps, batch, 4))

        def roll(core=core, params=params, acts=acts):
            _, st = jax.vmap(core.reset, in_axes=(0, None))(keys, params)

            def body(st, a):
                _, st2, r, _, _, info = jax.vmap(core.transition, in_axes=(0, 0, 0, None))(keys, st, a, params)
                return st2, (info["x_fine"], info["p_ch"], r, info["air_kg"], info["failure"])

            return jax.lax.scan(body, st, acts)[1]

        fns[name] = jax.jit(roll)
        res[name] = [np.asarray(o) for o in fns[name]()]
        print(name, "failures", int(res[name][-1].sum()), flush=True)
    timed = {k: f for k, f in fns.items() if not k.startswith("reference")}
    tm = _wp.interleaved({k: (lambda f=f: jax.block_until_ready(f())) for k, f in timed.items()}, rounds=rounds)
    ref = res["reference (adaptive, 1e-9)"]
    rows = []
    for k, (x, p, r, air, fail) in res.items():
        if k.startswith("reference"):
            continue
        dx = np.abs(x - ref[0])
        rows.append(dict(run=k, max_x_um=float(1e6 * dx.max()), rms_x_um=float(1e6 * np.sqrt((dx**2).mean())),
                         max_p_pa=float(np.abs(p - ref[1]).max()), max_reward=float(np.abs(r - ref[2]).max()),
                         air_rel=float(np.abs(air - ref[3]).max() / np.abs(ref[3]).max()),
                         failures=int(fail.sum()), env_steps_per_s=batch * n_steps / tm[k]["median_s"]))  # fmt: skip
        print(rows[-1], flush=True)
    stats = dict(x_range_mm=float(1e3 * np.ptp(ref[0])), reference_failures=int(ref[-1].sum()))
    return rows, stats


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--rollout-batch", type=int, default=32)
    ap.add_argument("--rollout-steps", type=int, default=40)
    args = ap.parse_args(argv)
    rows, ref_failures = interval_rows(args.batch, args.rounds)
    roll, stats = rollout_rows(args.rollout_batch, args.rollout_steps, args.rounds)
    base = rows[0]["plant_steps_per_s"]
    mach = machine()
    lines = [
        "# The split scheme for M0's 5 ms steps (bench/split_scheme.py, `epcjax.solvers._waveform`)", "",
        f"Machine: {mach['cpu']}, {mach['cores']} cores, load {mach['load_avg_1min']}, {mach['date']}.", "",
        f"## One interval, batch {args.batch}", "",
        f"One 5 ms interval of random IC1-projected duties from env states; Rodas5P (or ROS34PW2) at rtol = atol = "
        f"{TOL:g} in every block; errors against the monolithic solve at 1e-9 ({ref_failures} reference failures), "
        f"scaled by M0's state scale; medians of {args.rounds} interleaved rounds; bare plant (no meters).", "",
        "| scheme | plant steps/s | vs monolithic | solver steps (mean / max) | max scaled error (valves) | RMS scaled error | "
        "max error m_ch, p_ch, v_pst, x_pst (scaled) | failures |",
        "|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in rows:
        steps = (f"{r['steps_mean']:.1f} / {r['steps_max']}" if "steps_mean" in r else
                 f"valves {r['valve_steps_mean']:.1f} / {r['valve_steps_max']}, chamber {r['chamber_steps_mean']:.1f} / {r['chamber_steps_max']}")
        ch = ", ".join(f"{v:.1e}" for v in r["max_error_chamber"])
        lines.append(f"| {r['scheme']} | {r['plant_steps_per_s']:.0f} | {r['plant_steps_per_s'] / base:.2f}x | {steps} | "
                     f"{r['max_scaled_error']:.1e} ({r['max_scaled_error_valves']:.1e}) | {r['rms_scaled_error']:.1e} | {ch} | {r['failures']} |")  # fmt: skip
    lines += [
        "", f"## Env rollouts, batch {args.rollout_batch}, {args.rollout_steps} steps", "",
        f"`ClutchCore(model='m0', n_sub=5)` transitions under the same uniform random actions, against "
        f"`integrator='adaptive'` at 1e-9 (piston range {stats['x_range_mm']:.1f} mm, {stats['reference_failures']} "
        f"failures); x_pst on the 1 ms grid; env steps/s of the rollout at this small batch.", "",
        "| run | max / RMS x_pst error [um] | max p_ch error [Pa] | max reward error | air error (of max) | failures | env steps/s |",
        "|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in roll:
        lines.append(f"| {r['run']} | {r['max_x_um']:.2f} / {r['rms_x_um']:.2f} | {r['max_p_pa']:.0f} | {r['max_reward']:.1e} | "
                     f"{r['air_rel']:.1e} | {r['failures']} | {r['env_steps_per_s']:.0f} |")  # fmt: skip
    payload = dict(machine=mach, batch=args.batch, tol=TOL, rows=rows, reference_failures=ref_failures,
                   rollout_batch=args.rollout_batch, rollout_steps=args.rollout_steps, rollouts=roll, rollout_stats=stats)  # fmt: skip
    write("split_scheme", payload, "\n".join(lines) + "\n")
    return payload


if __name__ == "__main__":
    main()

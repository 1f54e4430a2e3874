"""Feasibility of a split scheme for M0's 5 ms control steps: the valve blocks apart from the
chamber/piston block (a prototype, not in the package).

    python bench/split_scheme.py [--batch 1024] [--grid 65] [--sweeps 1 2]

Why: `m0_env_bound.py` shows that the valve transients set M0's step count (one valve's pulse
alone takes about as many steps as the whole plant) and that with 16 evaluations of the
20-state right-hand side per Rodas5P step the env cannot reach 1e4 env steps/s on this CPU.
Here the interval is integrated by block Jacobi waveform relaxation instead:

1. the four valve blocks (i, v, x; 3 states each), vmapped, each with its own adaptive Rodas5P
   steps, its PWM switch-off as a jump time and the chamber pressure of the previous sweep (the
   first sweep holds p_ch at its start value; it enters only through the pressure force on a
   closed valve, (2.39)); strokes and velocities saved on a grid of ``--grid`` points;
2. the chamber/piston block (m_ch, p_ch, v_pst, x_pst) with the flow areas A_j(x_j(t)) from a
   C1 cubic Hermite interpolant of the saved strokes (values x_j, slopes v_j = dx_j/dt);
3. ``--sweeps`` > 1 repeats 1-2 with p_ch(t) from the previous chamber solve.

Compared side by side in one process with the monolithic M0 solve at the env's tolerance
(Rodas5P, rtol = atol = 1e-4), both against a monolithic reference at 1e-9, on ``--batch``
lanes: start states from the env (`envs.core.ClutchCore`, M0, after 10 random-duty steps), one
interval of uniform random duties projected onto IC1 as the env's ``"duty"`` action does.
Plant steps per second (the bare plant: no meters, no env work around it).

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
from epcjax import _rosenbrock  # noqa: E402
from epcjax.control.loop import ValveCommand  # noqa: E402
from epcjax.models.m0 import _four_valves  # noqa: E402
from epcjax.physics import chamber, piston, power_stage  # noqa: E402
from epcjax.physics import valve as pv  # noqa: E402
from epcjax.solve import ROSENBROCK  # noqa: E402

TOL = 1e-4  # the env's M0 tolerance (envs.core.fast_config)
VSCALE = jnp.asarray(np.asarray(epcjax.make_model("m0").state_scale)[:3])  # M0's scale of (i, v, x)


def valve_field(z, md, p_in, p_out, valve, params, sm):
    """d(i, v, x)/dt of one valve alone, on M0's scaled states ``z`` = (i, v, x) / VSCALE: the
    valve rows of M0 (2.51)-(2.62) with the power stage (2.43) and given port pressures [Pa]."""
    i, v, x = z * VSCALE
    d = params.disturbances
    u = power_stage.terminal_voltage(md, i, d.U_sup, params.power_stage, sm)  # (2.43)
    return pv.valve_rates(i, v, x, md, d.U_sup, p_in, p_out, u, valve, params.constants.mu0, sm) / VSCALE


def start_states(batch: int):
    """(y0 (batch, 16), t_off (batch, 4)): env states after 10 random-duty steps and the
    switch-off instants of one interval of random duties (IC1-projected; 0 = not switched on)."""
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
    # the env's own decoding of "duty" actions: IC1 projection, 1 us on-time resolution
    a = jax.random.uniform(jax.random.PRNGKey(7), (batch, 4))
    cmd = jax.vmap(lambda aa: core.decode_action(aa, {}, params.plant)[1])(a)
    return st.y[:, :16], cmd.t_off * cmd.on


def make(model, grid: int):
    p = model.params
    d, c, sm = p.disturbances, p.constants, model.smoothing
    valves = _four_valves(p)
    scale = np.asarray(model.state_scale)
    cscale = jnp.asarray(scale[12:])
    tab = ROSENBROCK["rodas5p"]
    tg = jnp.linspace(0.0, TS, grid)
    opts = dict(rtol=TOL, atol=TOL, dt0=1e-6, pcoeff=0.0, icoeff=1.0, max_steps=4096, tableau=tab)

    def mono(y, t_off, tol):
        cmd = ValveCommand(on=(t_off > 0).astype(float), t_off=jnp.where(t_off > 0, t_off, 0.0))
        cfg = epcjax.SolverConfig(solver="rodas5p", rtol=tol, atol=tol, dt0=1e-6, max_steps=100000)
        tr = epcjax.solve(model, cmd.to_schedule(0.0, TS), y, TS, t0=0.0, n_save=2, config=cfg, throw=False)
        return tr.y_final, tr.num_steps, tr.result_code

    def valve_block(j, yv0, t_off, p_ch, held: bool):
        vj = jax.tree_util.tree_map(lambda q: q[..., j], valves)
        on = t_off > 0

        def step_rhs(t_start, t_stop):
            md = jnp.where(on & (t_start < t_off), 1.0, 0.0)  # PWM on from 0 to t_off, held per step

            def f(t, z):
                pc = p_ch[0] if held else jnp.interp(t, tg, p_ch)
                p_in = jnp.where(j < 2, d.p_sup, pc)  # load valves p_sup -> p_ch, exhaust p_ch -> p_amb
                p_out = jnp.where(j < 2, pc, d.p_amb)
                return valve_field(z, md, p_in, p_out, vj, p, sm)

            return f

        jumps = jnp.array([jnp.where(on, t_off, 10.0 * TS)])
        res = _rosenbrock.integrate(step_rhs, yv0 / VSCALE, 0.0, TS, tg, jumps, autonomous=False, **opts)
        return res.ys * VSCALE, res.z_final * VSCALE, res.num_steps, res.result

    def hermite(t, X, V):
        h = tg[1] - tg[0]
        k = jnp.clip(jnp.floor(t / h).astype(int), 0, grid - 2)
        s = (t - tg[k]) / h
        h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
        h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
        return h00 * X[k] + h10 * h * V[k] + h01 * X[k + 1] + h11 * h * V[k + 1]

    def chamber_block(yc0, X, V):
        def step_rhs(t_start, t_stop):
            def f(t, z):
                yc = z * cscale
                x = hermite(t, X, V)
                y = jnp.concatenate([jnp.stack([jnp.zeros(4), jnp.zeros(4), x], 0).T.reshape(-1), yc])
                a = model._algebraic(y, jnp.zeros(4))  # flows from the strokes; the valve rows unused
                s_in, s_out = a["sigma"][0] + a["sigma"][1], a["sigma"][2] + a["sigma"][3]
                dm = chamber.mass_rate(s_in, s_out)  # (2.63)
                dp = chamber.pressure_rate(a["p_ch"], a["m_ch"], a["V"], a["v_pst"], s_in, s_out, d.T_sup, d.T_amb,
                                           c.kappa, c.R, p.chamber.k_ht, p.chamber.A_ht, p.piston.A_pst)  # (2.64)
                applied, F_c = model.piston_forces(a)
                dv = piston.acceleration(applied, model._friction(applied, F_c, a["v_pst"]), p.piston)  # (2.65)
                return jnp.stack([dm, dp, dv, a["v_pst"]]) / cscale

            return f

        res = _rosenbrock.integrate(step_rhs, yc0 / cscale, 0.0, TS, tg, None, autonomous=False, **opts)
        return res.ys * cscale, res.z_final * cscale, res.num_steps, res.result

    def split(y, t_off, sweeps: int):
        yv0 = y[:12].reshape(4, 3)
        p_ch = jnp.full((grid,), y[13])
        for k in range(sweeps):
            ys, zv, nv, cv = jax.vmap(valve_block, in_axes=(0, 0, 0, None, None))(jnp.arange(4), yv0, t_off, p_ch, k == 0)
            yc, zc, nc, cc = chamber_block(y[12:], ys[:, :, 2].T, ys[:, :, 1].T)
            p_ch = yc[:, 1]
        return jnp.concatenate([zv.reshape(-1), zc]), nv, nc, jnp.maximum(jnp.max(cv), cc)

    return mono, split


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--grid", type=int, default=65, help="saved valve stroke points per 5 ms")
    ap.add_argument("--sweeps", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    model = epcjax.make_model("m0")
    scale = np.asarray(model.state_scale)
    y0, t_off = start_states(args.batch)
    mono, split = make(model, args.grid)
    y_ref, _, c_ref = jax.jit(jax.vmap(lambda y, t: mono(y, t, 1e-9)))(y0, t_off)
    y_ref = np.asarray(y_ref)
    fns = {"monolithic": jax.jit(jax.vmap(lambda y, t: mono(y, t, TOL)))}
    for s in args.sweeps:
        fns[f"split, {s} sweep{'s' if s > 1 else ''}"] = jax.jit(jax.vmap(lambda y, t, s=s: split(y, t, s)))
    outs = {k: jax.block_until_ready(f(y0, t_off)) for k, f in fns.items()}
    tm = _wp.interleaved({k: (lambda f=f: jax.block_until_ready(f(y0, t_off))) for k, f in fns.items()}, rounds=args.rounds)
    rows = []
    for k, out in outs.items():
        e = np.abs(np.asarray(out[0]) - y_ref) / scale
        row = dict(scheme=k, median_s=tm[k]["median_s"], plant_steps_per_s=args.batch / tm[k]["median_s"],
                   max_scaled_error=float(e.max()), rms_scaled_error=float(np.sqrt((e**2).mean())),
                   max_error_chamber=[float(v) for v in e[:, 12:].max(axis=0)],
                   failures=int(np.sum(np.asarray(out[-1]) != 0)))  # fmt: skip
        if k == "monolithic":
            row.update(steps_mean=float(np.mean(out[1])), steps_max=int(np.max(out[1])))
        else:
            row.update(valve_steps_mean=float(np.mean(out[1])), valve_steps_max=int(np.max(out[1])),
                       chamber_steps_mean=float(np.mean(out[2])), chamber_steps_max=int(np.max(out[2])))  # fmt: skip
        rows.append(row)
        print(row, flush=True)
    base = rows[0]["plant_steps_per_s"]
    mach = machine()
    lines = [
        "# A split scheme for M0's 5 ms steps (bench/split_scheme.py, a prototype)", "",
        f"Machine: {mach['cpu']}, {mach['cores']} cores, load {mach['load_avg_1min']}, {mach['date']}.",
        f"Batch {args.batch} lanes, one 5 ms interval of random IC1-projected duties from env states; Rodas5P at "
        f"rtol = atol = {TOL:g} in every block; valve strokes saved on {args.grid} points; errors against the monolithic "
        f"solve at 1e-9 (scaled by M0's state scale); medians of {args.rounds} interleaved rounds.", "",
        "| scheme | plant steps/s | vs monolithic | solver steps (mean / max) | max scaled error | RMS scaled error | "
        "max error m_ch, p_ch, v_pst, x_pst | failures |",
        "|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for r in rows:
        steps = (f"{r['steps_mean']:.1f} / {r['steps_max']}" if "steps_mean" in r else
                 f"valves {r['valve_steps_mean']:.1f} / {r['valve_steps_max']}, chamber {r['chamber_steps_mean']:.1f} / {r['chamber_steps_max']}")
        ch = ", ".join(f"{v:.1e}" for v in r["max_error_chamber"])
        lines.append(f"| {r['scheme']} | {r['plant_steps_per_s']:.0f} | {r['plant_steps_per_s'] / base:.2f}x | {steps} | "
                     f"{r['max_scaled_error']:.1e} | {r['rms_scaled_error']:.1e} | {ch} | {r['failures']} |")  # fmt: skip
    payload = dict(machine=mach, batch=args.batch, grid=args.grid, tol=TOL, rows=rows,
                   reference_failures=int(np.sum(np.asarray(c_ref) != 0)))  # fmt: skip
    write("split_scheme", payload, "\n".join(lines) + "\n")
    return payload


if __name__ == "__main__":
    main()

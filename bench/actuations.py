"""Where SMC3 actuates its valves on M0 (R7), and what removing the hold chatter costs.

    python bench/actuations.py [--thr 3e-4 1e-4] [--out bench/results/rl]

Runs SMC3 through the nominal M0 env on both Section 5.6 tests (as `epcjax benchmark-policies`
does) and counts the actuations per 5 ms interval by phase: during a ramp of the reference,
while the reference is constant and the piston within ``--band`` of it ("hold"), and the rest
(the jumps). Then the same SMC3 with a hand-written hold gate (a diagnostic, not a policy: its
action is set to 0 while the reference preview is flat and |x_ref - x_meas| < thr), for each
``--thr`` (only at holds with x_ref >= ``--min-ref``): chi, the spec entries failed and the
actuations. Writes ``actuations.json`` and
``actuations.md``; about 80 s per run on the 2-core CPU. Results: docs/rl.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import epcjax  # noqa: F401  (float64)
from _common import machine
from epcjax.control.indices import actuation_events
from epcjax.io import dumps

TS = 5e-3


def by_phase(logs: dict, band: float) -> dict:
    """Actuations of member 0 of a `training.evaluate.rollout` log, by valve and by phase."""
    ev = actuation_events(logs["valves_on"][0], logs["t_off"][0], TS)  # R7 per interval
    t = np.asarray(logs["t"][0]) - TS  # interval starts (info["t"] is the end)
    sample = jax.tree_util.tree_map(lambda a: a[0], logs["reference"])(t)  # the `Reference` at t
    x_ref, ramp = np.asarray(sample.r), np.asarray(sample.r1) != 0
    hold = ~ramp & (np.abs(x_ref - np.asarray(logs["x_pst"][0])) < band)
    n = ev.sum(axis=1)
    out = {"total": int(ev.sum()), "per_valve": dict(zip(("sl", "bl", "se", "be"), map(int, ev.sum(axis=0)))),
           "ramp": int(n[ramp].sum()), "hold": int(n[hold].sum()), "other": int(n[~ramp & ~hold].sum()),
           "hold_by_level_mm": {}}  # fmt: skip
    for lvl in np.unique(np.round(x_ref[hold] * 1e3, 1)):
        m = hold & (np.round(x_ref * 1e3, 1) == lvl)
        out["hold_by_level_mm"][f"{lvl:g}"] = int(n[m].sum())
    return out


class HoldGate(eqx.Module):
    """SMC3 with its action set to 0 while the reference preview is flat and the measured stroke
    is within ``thr`` [m] of the reference (a diagnostic of what the hold chatter buys)."""

    base: eqx.Module
    thr: float
    i_ref: int = eqx.field(static=True)
    n_preview: int = eqx.field(static=True)
    min_ref: float = 0.0  # gate only holds at x_ref >= min_ref [m]

    def __call__(self, key, obs, state):
        from epcjax.control.base import X100

        a = self.base(key, obs, state)
        ref = obs[self.i_ref : self.i_ref + self.n_preview]
        flat = jnp.max(jnp.abs(ref - ref[0])) < 1e-6
        hold = flat & (jnp.abs(ref[0] - obs[0]) * X100 < self.thr)  # obs[0]: x_meas / X100
        hold = hold & (ref[0] * X100 >= self.min_ref)
        return jnp.where(hold, 0.0, a)


def _row(m: dict) -> dict:
    return {"chi": m["chi"], "actuations": int(m["actuations"]), "air_g": 1e3 * m["air_kg"],
            "failed": [k for k, v in m["spec_pass"].items() if not v],
            "eps2_step": m["eps2_step"], "eps2_engagement": m["eps2_engagement"]}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--thr", type=float, nargs="*", default=[3e-4], help="hold-gate thresholds [m] (default 3e-4)")
    ap.add_argument("--min-ref", type=float, default=0.0, help="gate only holds at x_ref >= this [m] (default 0)")
    ap.add_argument("--band", type=float, default=5e-4, help="'hold' band around the reference [m] (default 5e-4)")
    ap.add_argument("--out", default="bench/results/rl", help="output directory")
    args = ap.parse_args(argv)

    from training.baselines import smc_policy
    from training.benchmark import m0_env
    from training.evaluate import evaluate_tests

    core, params = m0_env()
    keys = jax.random.split(jax.random.PRNGKey(0), 1)
    smc = smc_policy(core, params, name="SMC3")
    t0 = time.perf_counter()
    r = evaluate_tests(core, params, smc, keys, desc="SMC3")
    res = {"machine": machine(), "band_m": args.band, "SMC3": _row(r["members"][0]),
           "phases": {test: by_phase(lg, args.band) for test, lg in r["logs"].items()}, "gates": []}  # fmt: skip
    i_ref = core.obs_names().index("ref_0")
    for thr in args.thr:
        g = evaluate_tests(core, params, HoldGate(smc, thr, i_ref, core.n_preview, args.min_ref), keys, desc=f"gate {thr:g}")
        res["gates"].append({"thr_m": thr, "min_ref_m": args.min_ref, **_row(g["members"][0])})
    res["wall_s"] = time.perf_counter() - t0
    lines_machine = f"{res['machine']['cpu']}, {res['machine']['cores']} cores, {res['machine']['date']}; {res['wall_s']:.0f} s"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "actuations.json").write_text(dumps(res, indent=1))
    lines = [f"# SMC3's actuations on M0 by phase (hold = reference constant, piston within {args.band * 1e3:g} mm)", "",
             "| test | total | per valve (sl, bl, se, be) | ramps | holds (by x_ref [mm]) | other |", "|---|---|---|---|---|---|"]  # fmt: skip
    for test, ph in res["phases"].items():
        lv = ", ".join(f"{k}: {v}" for k, v in ph["hold_by_level_mm"].items())
        lines.append(f"| {test} | {ph['total']} | {', '.join(map(str, ph['per_valve'].values()))} | {ph['ramp']} | "
                     f"{ph['hold']} ({lv}) | {ph['other']} |")  # fmt: skip
    lines += ["", "| policy | chi | actuations | air [g] | eps2 step / eng. [%] | failed spec entries |", "|---|---|---|---|---|---|"]
    for name, row in [("SMC3", res["SMC3"])] + [(f"SMC3 + hold gate {g['thr_m'] * 1e3:g} mm (x_ref >= {g['min_ref_m'] * 1e3:g} mm)", g) for g in res["gates"]]:
        lines.append(f"| {name} | {row['chi']:.3f} | {row['actuations']} | {row['air_g']:.1f} | "
                     f"{row['eps2_step']:.1f} / {row['eps2_engagement']:.1f} | {', '.join(row['failed'])} |")  # fmt: skip
    lines += ["", f"`python bench/actuations.py --thr {' '.join(f'{t:g}' for t in args.thr)} --min-ref {args.min_ref:g}` on {lines_machine}."]
    (out / "actuations.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: default smoothing against the exact hard mode on every scenario, and width convergence.

    python bench/smoothing.py

For every scenario of MODEL.md and every model that runs it, the L2 deviation (3.3) of p_ch and
x_pst between the default smooth solution and the exact hard-mode solution (M0: the event solver
of epcjax.solvers._hybrid), with step counts and wall times; then the x_pst deviation on
`disengage-small` for width scales 8, 4, 2, 1, 0.5, 0.25. Writes bench/results/smoothing.json/.md.
"""

from __future__ import annotations

import time

import epcjax
from epcjax.analysis.deviation import l2_deviation
from epcjax.scenarios import NAMES, get_scenario
from _common import machine, write

N_SAVE = 2801


def _run(model, scenario):
    t = time.perf_counter()
    tr = epcjax.simulate(model, scenario, n_save=N_SAVE)
    tr.y.block_until_ready()
    return tr, time.perf_counter() - t


def main() -> None:
    rows = []
    for scenario in NAMES:
        for name in get_scenario(scenario).models:
            smooth, w_s = _run(epcjax.make_model(name), scenario)
            hard, w_h = _run(epcjax.make_model(name, smoothing="hard"), scenario)
            rows.append({
                "scenario": scenario, "model": name,
                "eps_p_ch_%": float(l2_deviation(hard.t, hard.state("p_ch"), smooth.state("p_ch"))),
                "eps_x_pst_%": float(l2_deviation(hard.t, hard.state("x_pst"), smooth.state("x_pst"))),
                "steps_smooth": int(smooth.num_steps), "steps_hard": int(hard.num_steps),
                "wall_smooth_s": w_s, "wall_hard_s": w_h,
            })  # fmt: skip
            print(rows[-1], flush=True)
    hard, _ = _run(epcjax.make_model("m0", smoothing="hard"), "disengage-small")
    conv = []
    for scale in (8.0, 4.0, 2.0, 1.0, 0.5, 0.25):
        tr, w = _run(epcjax.make_model("m0", smoothing=scale), "disengage-small")
        conv.append({"scale": scale, "eps_x_pst_%": float(l2_deviation(hard.t, hard.state("x_pst"), tr.state("x_pst"))),
                     "eps_p_ch_%": float(l2_deviation(hard.t, hard.state("p_ch"), tr.state("p_ch"))),
                     "steps": int(tr.num_steps), "wall_s": w})  # fmt: skip
    payload = {"machine": machine(), "n_save": N_SAVE, "rows": rows, "convergence_disengage_small_m0": conv}
    lines = ["Default smoothing vs exact hard mode, L2 deviation (3.3) in % (first calls include compilation).", "",
             "| scenario | model | eps p_ch [%] | eps x_pst [%] | steps smooth | steps hard |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scenario']} | {r['model'].upper()} | {r['eps_p_ch_%']:.3f} | {r['eps_x_pst_%']:.3f} "
                     f"| {r['steps_smooth']} | {r['steps_hard']} |")  # fmt: skip
    lines += ["", "Width convergence on `disengage-small` (M0): widths = scale x defaults.", "",
              "| scale | eps x_pst [%] | eps p_ch [%] | steps |", "|---|---|---|---|"]
    for c in conv:
        lines.append(f"| {c['scale']} | {c['eps_x_pst_%']:.4f} | {c['eps_p_ch_%']:.4f} | {c['steps']} |")
    m = payload["machine"]
    lines += ["", f"Machine: {m['cpu']}, {m['cores']} cores, jax {m['jax']}, {m['date']}."]
    write("smoothing", payload, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()

"""Compile time of each jitted entry point (first call), each in a fresh process.

    python bench/compile_time.py [--repeats 1]

For each entry point a new Python process imports epcjax, builds the arguments, then times
(a) trace + lower + XLA compile of the entry point (``.lower(...).compile()``) where it has one,
(b) the first call and (c) the second call; first - second is the compile estimate of a user's
first call. Processes run one after another (never two at once) so that they share the machine
alike. Writes bench/results/compile_time.json and .md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from _common import machine, write

HERE = Path(__file__).resolve().parent

SNIPPET = r"""
import json, time, sys
t_import = time.perf_counter()
import jax, jax.numpy as jnp, equinox as eqx, numpy as np
import epcjax
from epcjax.solvers import evaluate_outputs
name, what = sys.argv[1], sys.argv[2]
model = epcjax.make_model(name)
setup = epcjax.get_scenario("clutching").setup(name)
lam_names = ("A_pst", "V_d", "m_pst", "k_pst", "mu_pst", "alpha")
lam0 = jnp.asarray([float(epcjax.params.get(model.params, k)) for k in lam_names])

def traj(lam, cfg):
    p = epcjax.params.replace(model.params, **dict(zip(lam_names, lam)))
    m = eqx.tree_at(lambda mm: mm.params, model, p)
    return epcjax.solve(m, setup.inputs, setup.y0, setup.t1, n_save=1401, config=cfg, throw=False).y

if what.startswith("solve:"):
    solver, root = what.split(":")[1:3]
    cfg = epcjax.SolverConfig(solver=solver, root_finder=root)
    fn = lambda: epcjax.simulate(model, "clutching", n_save=1401, config=cfg).y.block_until_ready()
elif what == "outputs":
    tr = epcjax.simulate(model, "clutching", n_save=1401)
    fn = lambda: jax.block_until_ready(evaluate_outputs(model, setup.inputs, tr))
elif what == "jacfwd":
    f = jax.jit(jax.jacfwd(lambda lam: traj(lam, epcjax.SolverConfig(adjoint="forward"))))
    fn = lambda: f(lam0).block_until_ready()
elif what == "grad":
    f = jax.jit(jax.grad(lambda lam: jnp.mean(traj(lam, epcjax.SolverConfig())[:, -1] ** 2)))
    fn = lambda: f(lam0).block_until_ready()
elif what.startswith("vmap"):
    b = int(what[4:])
    f = jax.jit(jax.vmap(lambda lam: traj(lam, epcjax.SolverConfig())))
    lams = jnp.tile(lam0, (b, 1))
    fn = lambda: f(lams).block_until_ready()
t0 = time.perf_counter(); fn(); first = time.perf_counter() - t0
t0 = time.perf_counter(); fn(); second = time.perf_counter() - t0
print("RESULT " + json.dumps({"first_s": first, "second_s": second, "compile_s": first - second}))
"""

ENTRIES = [
    ("m0", "solve:rodas5p:newton", "epcjax.simulate M0 (default: Rodas5P)"),
    ("m0", "solve:kvaerno5:newton", "epcjax.simulate M0, diffrax Kvaerno5 + Newton (old default)"),
    ("m1", "solve:rodas5p:newton", "epcjax.simulate M1 (Rodas5P)"),
    ("m2", "solve:rodas5p:newton", "epcjax.simulate M2 (Rodas5P)"),
    ("m2", "solve:tsit5:newton", "epcjax.simulate M2, diffrax Tsit5"),
    ("m0", "outputs", "evaluate_outputs M0"),
    ("m0", "jacfwd", "jax.jit(jax.jacfwd(solve)) M0, 6 params (forward adjoint)"),
    ("m0", "grad", "jax.jit(jax.grad(loss of solve)) M0, 6 params (checkpointed adjoint)"),
    ("m0", "vmap16", "jax.jit(jax.vmap(solve)) M0, batch 16"),
]


def run_entry(name, what):
    out = subprocess.run([sys.executable, "-c", SNIPPET, name, what], capture_output=True, text=True, cwd=HERE)
    for line in out.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    return {"error": (out.stderr or out.stdout)[-400:]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=1, help="fresh processes per entry point (median)")
    ap.add_argument("--only", nargs="*", default=None, help="entry labels containing any of these strings")
    args = ap.parse_args(argv)
    rows = []
    for name, what, label in ENTRIES:
        if args.only and not any(s in label for s in args.only):
            continue
        runs = [run_entry(name, what) for _ in range(args.repeats)]
        ok = [r for r in runs if "error" not in r]
        row = {"entry": label, "model": name, "what": what, "runs": runs}
        if ok:
            for key in ("first_s", "second_s", "compile_s"):
                row[key] = float(sorted(r[key] for r in ok)[len(ok) // 2])
        rows.append(row)
        print(label, {k: row.get(k) for k in ("first_s", "compile_s")}, flush=True)
    m0 = next((r for r in rows if r["what"] == "solve:rodas5p:newton" and r["model"] == "m0"), None)
    kv = next((r for r in rows if r["what"] == "solve:kvaerno5:newton"), None)
    targets = {}
    if m0 and "first_s" in m0:
        targets["first-call compile of the M0 solve <= 10 s"] = m0["compile_s"] <= 10.0
    payload = {"machine": machine(), "repeats": args.repeats, "entries": rows, "targets": targets}
    mm = payload["machine"]
    lines = [f"Compile time (fresh process per entry, {args.repeats} each); {mm['cpu']}, {mm['cores']} cores (shared), "
             f"load {mm['load_avg_1min']}, {mm['date']}.", "",
             "| entry point | first call [s] | second call [s] | compile estimate [s] |", "|---|---|---|---|"]  # fmt: skip
    for r in rows:
        if "first_s" in r:
            lines.append(f"| {r['entry']} | {r['first_s']:.1f} | {r['second_s']:.2f} | {r['compile_s']:.1f} |")
        else:
            lines.append(f"| {r['entry']} | failed | | |")
    if m0 and kv and "compile_s" in m0 and "compile_s" in kv:
        lines += ["", f"M0 compile, Rodas5P / Kvaerno5: {m0['compile_s']:.1f} / {kv['compile_s']:.1f} s "
                  f"({kv['compile_s'] / m0['compile_s']:.1f}x less)."]  # fmt: skip
    lines += [""] + [f"- {k}: {'met' if v else 'NOT met'}" for k, v in targets.items()] + [""]
    write("compile_time", payload, "\n".join(lines) + "\n")
    return payload


if __name__ == "__main__":
    main()

"""Compile time of the entry points a user calls first, in a first and a second process.

    python bench/compile_time.py [--repeats 1] [--only LABEL ...] [--base REV]

For each entry point, two fresh processes run one after another (never two at once, so that they
share the machine alike) with one new, empty persistent-cache folder (``EPCJAX_CACHE_DIR``; the
cache is on by default, `epcjax.compile_cache`): the first process fills it,
the second finds it. Each process imports epcjax, builds the arguments and times the first and
the second call; JAX's own monitoring events split the first call into tracing (jaxpr), lowering
(StableHLO) and XLA compilation, and count the programs compiled (not served from the cache) and
loaded from it. ``first - second`` is what a user waits for before the first result.

Targets (issue "derivatives that compile in seconds"): the first call of a derivative of an M0
solve (forward S(t) for 6 parameters, and a reverse-mode gradient) compiles in at most 15 s, and
a second process compiles nothing. ``--base REV`` also runs each entry point's first process on
an earlier commit (checked out into a temporary git worktree, imported through ``PYTHONPATH``),
right before this version's, for a side-by-side ratio. Writes bench/results/compile_time.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import RESULTS, machine, write

HERE = Path(__file__).resolve().parent

SNIPPET = r"""
import json, sys, time
from collections import Counter
import jax
durations, events = Counter(), Counter()
jax.monitoring.register_event_duration_secs_listener(lambda e, d, **kw: durations.update({e: d}))
jax.monitoring.register_event_listener(lambda e, **kw: events.update({e: 1}))
import jax.numpy as jnp, equinox as eqx
import epcjax
from epcjax.analysis import sensitivity as sens
name, what = sys.argv[1], sys.argv[2]
LAM = ("A_pst", "V_d", "m_pst", "k_pst", "mu_pst", "alpha")
if what not in ("env", "vec256"):
    model = epcjax.make_model(name)
    setup = epcjax.get_scenario("clutching").setup(name)
    lam0 = jnp.asarray([float(epcjax.params.get(model.params, k)) for k in LAM])

def traj(lam, cfg):
    p = epcjax.params.replace(model.params, **dict(zip(LAM, lam)))
    m = eqx.tree_at(lambda mm: mm.params, model, p)
    return epcjax.solve(m, setup.inputs, setup.y0, setup.t1, n_save=1401, config=cfg, throw=False).y

if what == "simulate":
    fn = lambda: epcjax.simulate(model, "clutching", n_save=1401).y.block_until_ready()
elif what == "sensitivity":
    pr = sens.make_problem(model, "clutching", LAM, n_save=1401)
    fn = lambda: sens.sensitivity(pr, "forward", check=False).S
elif what == "gradient":
    pr = sens.make_problem(model, "clutching", LAM, n_save=1401)
    objective = lambda tr: jnp.mean(tr.y[:, 15] ** 2)  # one function object: a new one is a new program
    fn = lambda: sens.gradient(pr, objective)[1].block_until_ready()
elif what == "jacfwd":
    f = jax.jit(jax.jacfwd(lambda lam: traj(lam, epcjax.SolverConfig(adjoint="forward"))))
    fn = lambda: f(lam0).block_until_ready()
elif what == "grad":
    f = jax.jit(jax.grad(lambda lam: jnp.mean(traj(lam, epcjax.SolverConfig())[:, 15] ** 2)))
    fn = lambda: f(lam0).block_until_ready()
elif what == "gradient_w":
    pr = sens.make_problem(model, "clutching", LAM, n_save=1401)
    objective = lambda tr: jnp.mean(tr.y[:, 15] ** 2)
    cfg = epcjax.SolverConfig(solver=epcjax.ROS34PW2())
    fn = lambda: sens.gradient(pr, objective, config=cfg)[1].block_until_ready()
elif what == "grad_w":
    cfg = epcjax.SolverConfig(solver=epcjax.ROS34PW2())
    f = jax.jit(jax.grad(lambda lam: jnp.mean(traj(lam, cfg)[:, 15] ** 2)))
    fn = lambda: f(lam0).block_until_ready()
elif what == "jacfwd_w":
    f = jax.jit(jax.jacfwd(lambda lam: traj(lam, epcjax.SolverConfig(solver=epcjax.ROS34PW2(), adjoint="forward"))))
    fn = lambda: f(lam0).block_until_ready()
elif what == "grad_unrolled":
    cfg = epcjax.SolverConfig(solver=epcjax.Rodas5P(rolled_stages=False))
    f = jax.jit(jax.grad(lambda lam: jnp.mean(traj(lam, cfg)[:, 15] ** 2)))
    fn = lambda: f(lam0).block_until_ready()
elif what == "env":
    import gymnasium as gym, numpy as np
    env = gym.make("epcjax/ClutchM0-v0")
    env.reset(seed=0)
    a = np.full(4, 0.5)
    fn = lambda: env.step(a)
elif what == "vec256":
    import gymnasium as gym, numpy as np
    env = gym.make_vec("epcjax/ClutchM0-v0", num_envs=256, vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    a = np.full((256, 4), 0.5)
    fn = lambda: env.step(a)
durations.clear(); events.clear()
t0 = time.perf_counter(); fn(); first = time.perf_counter() - t0
snap_d, snap_e = dict(durations), dict(events)
t0 = time.perf_counter(); fn(); second = time.perf_counter() - t0
requests = snap_e.get("/jax/compilation_cache/compile_requests_use_cache", 0)
hits = snap_e.get("/jax/compilation_cache/cache_hits", 0)
print("RESULT " + json.dumps({
    "first_s": first, "second_s": second, "compile_s": first - second,
    "trace_s": snap_d.get("/jax/core/compile/jaxpr_trace_duration", 0.0),
    "lower_s": snap_d.get("/jax/core/compile/jaxpr_to_mlir_module_duration", 0.0),
    "backend_s": snap_d.get("/jax/core/compile/backend_compile_duration", 0.0),
    "cache_load_s": snap_d.get("/jax/compilation_cache/cache_retrieval_time_sec", 0.0),
    "programs": requests, "compiled": requests - hits, "loaded": hits,
    "cache_dir": jax.config.jax_compilation_cache_dir}))
"""

ENTRIES = [
    ("m0", "simulate", "epcjax.simulate M0 (Rodas5P)"),
    ("m1", "simulate", "epcjax.simulate M1 (Rodas5P)"),
    ("m2", "simulate", "epcjax.simulate M2 (Rodas5P)"),
    ("m0", "sensitivity", "sens.sensitivity M0, forward S(t), 6 params"),
    ("m0", "gradient", "sens.gradient M0, reverse mode, 6 params"),
    ("m0", "jacfwd", "jax.jit(jax.jacfwd(solve)) M0, 6 params"),
    ("m0", "grad", "jax.jit(jax.grad(loss of solve)) M0, 6 params"),
    ("m0", "grad_unrolled", "jax.jit(jax.grad(loss of solve)) M0, 6 params, Rodas5P(rolled_stages=False)"),
    ("m0", "gradient_w", "sens.gradient M0, reverse mode, 6 params, ROS34PW2"),
    ("m0", "jacfwd_w", "jax.jit(jax.jacfwd(solve)) M0, 6 params, ROS34PW2"),
    ("m0", "grad_w", "jax.jit(jax.grad(loss of solve)) M0, 6 params, ROS34PW2"),
    ("m0", "env", "gymnasium.make('epcjax/ClutchM0-v0').step"),
    ("m0", "vec256", "gymnasium.make_vec('epcjax/ClutchM0-v0', 256).step"),
]
DERIVATIVES = ("sensitivity", "gradient", "jacfwd", "grad", "grad_unrolled", "gradient_w", "jacfwd_w", "grad_w")


def run_entry(name: str, what: str, cache: Path, pythonpath: str | None = None) -> dict:
    env = dict(os.environ, EPCJAX_CACHE_DIR=str(cache), EPCJAX_COMPILE_CACHE="1")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", SNIPPET, name, what], capture_output=True, text=True,
                         cwd=pythonpath or HERE, env=env)  # fmt: skip
    for line in out.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    return {"error": (out.stderr or out.stdout)[-400:]}


def _median(runs: list[dict], key: str) -> float:
    vals = sorted(r[key] for r in runs)
    return float(vals[len(vals) // 2])


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=1, help="process pairs per entry point (median)")
    ap.add_argument("--only", nargs="*", default=None,
                    help="entry labels containing any of these strings (re-measured into the existing results)")
    ap.add_argument("--base", default=None, help="also time the first process of this earlier commit")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="epcjax-base-") as wt_root:
        wt = None
        if args.base:
            wt = str(Path(wt_root) / "base")
            subprocess.run(["git", "-C", str(HERE.parent), "worktree", "add", "--detach", wt, args.base], check=True,
                           capture_output=True)  # fmt: skip
        try:
            rows = _rows(args, wt)
        finally:
            if wt:
                subprocess.run(["git", "-C", str(HERE.parent), "worktree", "remove", "--force", wt], capture_output=True)
    if args.only and (RESULTS / "compile_time.json").exists():  # keep the rows not re-measured
        new = {r["entry"]: r for r in rows}
        old = json.loads((RESULTS / "compile_time.json").read_text()).get("entries", [])
        rows = [new.pop(r["entry"], r) for r in old] + list(new.values())
    targets = {}
    for r in rows:
        if r["what"] in DERIVATIVES and "first_process" in r:
            targets[f"{r['entry']}: first compile <= 15 s"] = r["first_process"]["compile_s"] <= 15.0
        if "second_process" in r:
            targets[f"{r['entry']}: nothing compiled in a second process"] = r["second_process"]["compiled"] == 0
    payload = {"machine": machine(), "repeats": args.repeats, "entries": rows, "targets": targets}
    write("compile_time", payload, render(payload))
    return payload


def _rows(args, wt: str | None) -> list[dict]:
    rows = []
    for name, what, label in ENTRIES:
        if args.only and not any(s in label for s in args.only):
            continue
        pairs, base = [], []
        for _ in range(args.repeats):
            if wt:  # the earlier commit's first process, right before this version's
                with tempfile.TemporaryDirectory(prefix="epcjax-cache-") as tmp:
                    base.append(run_entry(name, what, Path(tmp), wt))
            with tempfile.TemporaryDirectory(prefix="epcjax-cache-") as tmp:
                pairs.append((run_entry(name, what, Path(tmp)), run_entry(name, what, Path(tmp))))
        ok = [(a, b) for a, b in pairs if "error" not in a and "error" not in b]
        row = {"entry": label, "model": name, "what": what, "runs": pairs}
        if ok:
            for i, tag in ((0, "first_process"), (1, "second_process")):
                row[tag] = {k: _median([p[i] for p in ok], k) for k in
                            ("first_s", "second_s", "compile_s", "trace_s", "lower_s", "backend_s", "cache_load_s",
                             "compiled", "loaded")}  # fmt: skip
        else:
            row["error"] = next(r["error"] for p in pairs for r in p if "error" in r)
        base_ok = [b for b in base if "error" not in b]
        if base_ok:
            row["base_first_process"] = {k: _median(base_ok, k) for k in ("compile_s", "trace_s", "lower_s", "backend_s")}
            row["base"] = args.base
        rows.append(row)
        print(label, {k: row.get(k) for k in ("first_process", "second_process")}, flush=True)
    return rows


def render(payload: dict) -> str:
    mm = payload["machine"]
    L = [f"Compile time, a first and a second process per entry point ({payload['repeats']} pair each; the "
         f"second finds the persistent cache the first filled); {mm['cpu']}, {mm['cores']} cores (shared), load "
         f"{mm['load_avg_1min']}, {mm['date']}. `python bench/compile_time.py`", "",
         "first call - second call = what the user waits for; its parts from JAX's monitoring events: tracing "
         "(jaxpr), lowering, XLA compile (or, in the second process, loading from the cache); programs: compiled "
         "/ loaded from the cache.", "",
         "| entry point | first process: wait [s] | trace / lower / XLA [s] | programs | second process: wait [s] | "
         "trace / lower / load [s] | programs compiled / loaded | run (second process, second call) [s] |",
         "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in payload["entries"]:
        if "first_process" not in r:
            L.append(f"| {r['entry']} | failed | | | | | | |")
            continue
        a, b = r["first_process"], r["second_process"]
        L.append(f"| {r['entry']} | {a['compile_s']:.1f} | {a['trace_s']:.1f} / {a['lower_s']:.1f} / "
                 f"{a['backend_s']:.1f} | {a['compiled']:.0f} | {b['compile_s']:.1f} | {b['trace_s']:.1f} / "
                 f"{b['lower_s']:.1f} / {b['backend_s']:.1f} | {b['compiled']:.0f} / {b['loaded']:.0f} | "
                 f"{b['second_s']:.3f} |")  # fmt: skip
    based = [r for r in payload["entries"] if "base_first_process" in r and "first_process" in r]
    if based:
        L += ["", f"The first process of {based[0]['base']} (with an empty persistent-cache folder), each run right "
              "before this version's:", "", "| entry point | earlier: wait, trace / lower / XLA [s] | this version: "
              "wait, trace / lower / XLA [s] | earlier / this |", "|---|---|---|---|"]  # fmt: skip
        for r in based:
            o, a = r["base_first_process"], r["first_process"]
            L.append(f"| {r['entry']} | {o['compile_s']:.1f}, {o['trace_s']:.1f} / {o['lower_s']:.1f} / "
                     f"{o['backend_s']:.1f} | {a['compile_s']:.1f}, {a['trace_s']:.1f} / {a['lower_s']:.1f} / "
                     f"{a['backend_s']:.1f} | {o['compile_s'] / a['compile_s']:.2f} |")  # fmt: skip
    L += [""] + [f"- {k}: {'met' if v else 'NOT met'}" for k, v in payload["targets"].items()] + [""]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()

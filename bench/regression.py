"""This checkout against an earlier commit, side by side: the rows users feel most.

    python bench/regression.py [--base da7467e] [--rounds 3] [--repeats 5]

The earlier commit is checked out into a temporary git worktree and imported through
``PYTHONPATH``; each round runs one fresh process per version at the same time, each pinned to
one core (``taskset``; the cores swap every round), so that both see the same machine load at the
same moment; each process compiles once and then times ``--repeats`` calls of every row. Reported: medians over the rounds' medians, and the ratio new / base. Rows: the default
solve of M0, M1, M2 (clutching), M0's S(t) by jacfwd for 6 parameters with ROS34PW2, M0's
reverse gradient, a vmapped M2 batch of 256, and a batch-64 step of the M0 env core.
Writes bench/results/regression.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import machine, write

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

WORKER = r"""
import json, statistics, sys, time
import jax, jax.numpy as jnp, numpy as np
import epcjax
try:
    from epcjax.analysis import sensitivity as sens
except ImportError:
    from epcjax import sensitivity as sens
repeats = int(sys.argv[1])
rows = {}

def timed(name, fn):
    jax.block_until_ready(fn())
    walls = []
    for _ in range(repeats):
        t = time.perf_counter(); jax.block_until_ready(fn()); walls.append(time.perf_counter() - t)
    rows[name] = statistics.median(walls)

for m in ("m0", "m1", "m2"):
    model = epcjax.make_model(m)
    timed(f"{m.upper()} clutching, default solve", lambda: epcjax.simulate(model, "clutching", n_save=1401).y)
m0 = epcjax.make_model("m0")
names = ("A_pst", "V_d", "k_pst", "mu_pst", "c_pst", "p_sup")
pr = sens.make_problem(m0, "clutching", names, n_save=281)
cfg = epcjax.SolverConfig(solver="ros34pw2", rtol=2e-6, atol=2e-6)
timed("M0 S(t), jacfwd, 6 params (ros34pw2)", lambda: sens.sensitivity(pr, "forward", cfg, check=False).S)
obj = lambda tr: jnp.sum(tr.y[:, 15] ** 2)
timed("M0 reverse gradient (ros34pw2)", lambda: sens.gradient(pr, obj, cfg)[1])
m2 = epcjax.make_model("m2")
setup = epcjax.get_scenario("clutching").setup("m2")
V = jnp.linspace(4e-4, 8e-4, 256)
def batch(V):
    def one(v):
        p = epcjax.params.replace(m2.params, V_d=v)
        return epcjax.solve(type(m2)(params=p, smoothing=m2.smoothing), setup.inputs, setup.y0, setup.t1, n_save=281,
                            throw=False).y[-1]
    return jax.vmap(one)(V)
bj = jax.jit(batch)
timed("M2 clutching, vmapped batch of 256", lambda: bj(V))
from envs.core import ClutchCore
core = ClutchCore(model="m0", action="duty")
params = core.default_params()
keys = jax.random.split(jax.random.PRNGKey(0), 64)
obs, state = jax.jit(jax.vmap(core.reset, in_axes=(0, None)))(keys, params)
acts = jax.random.uniform(jax.random.PRNGKey(1), (64, 4))
step = jax.jit(jax.vmap(core.step, in_axes=(0, 0, 0, None)))
timed("M0 env core, one step at batch 64", lambda: step(keys, state, acts, params)[0])
print("ROWS" + json.dumps({"file": epcjax.__file__, "rows": rows}))
"""


def start_version(pythonpath: str | None, repeats: int, core: int) -> subprocess.Popen:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen(["taskset", "-c", str(core), sys.executable, "-c", WORKER, str(repeats)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=pythonpath or str(ROOT))  # fmt: skip


def collect(proc: subprocess.Popen, what: str) -> dict:
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"worker failed ({what}):\n{err[-3000:]}")
    line = next(ln for ln in out.splitlines() if ln.startswith("ROWS"))
    return json.loads(line[4:])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="da7467e", help="the earlier commit")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        wt = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(wt), args.base], check=True,
                       capture_output=True)  # fmt: skip
        try:
            per = {"base": [], "new": []}
            for r in range(args.rounds):
                cores = {"base": r % 2, "new": 1 - r % 2}
                procs = {w: start_version(str(wt) if w == "base" else None, args.repeats, cores[w]) for w in per}
                for which, proc in procs.items():
                    res = collect(proc, which)
                    assert (which == "base") == (str(wt) in res["file"]), (which, res["file"])
                    per[which].append(res["rows"])
                    print(which, f"core {cores[which]}", json.dumps(res["rows"]), flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(wt)], capture_output=True)
    names = list(per["new"][0])
    med = {w: {n: statistics.median(r[n] for r in per[w]) for n in names} for w in per}
    rows = [dict(row=n, base_s=med["base"][n], new_s=med["new"][n], ratio=med["new"][n] / med["base"][n]) for n in names]
    lines = [f"# This checkout against {args.base}, side by side (bench/regression.py)", "",
             f"{args.rounds} rounds of one fresh process per version running at the same time, each pinned to one "
             f"core (swapped every round); each figure the median over rounds of the median of {args.repeats} calls "
             "after a compile. Ratio <= 1.05: no regression beyond 5 %.", "",
             "| row | base [s] | new [s] | new / base |", "|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['row']} | {r['base_s']:.4f} | {r['new_s']:.4f} | {r['ratio']:.3f} |")
    write("regression", dict(machine=machine(), base=args.base, rounds=args.rounds, repeats=args.repeats, rows=rows,
                             per_round=per), "\n".join(lines) + "\n")  # fmt: skip


if __name__ == "__main__":
    main()

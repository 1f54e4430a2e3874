"""This checkout against an earlier commit, side by side: the rows users feel most.

    python bench/regression.py [--base da7467e] [--new REV] [--rounds 4] [--repeats 9] [--min-seconds 2]

The earlier commit (and, with ``--new``, the later one instead of this checkout) is checked out
into a temporary git worktree and imported through ``PYTHONPATH``; each round runs one fresh
process per version at the same time, each pinned to one core (``taskset``; the cores swap every
round), so that both see the same machine load at the same moment; each process compiles once and
then times every row for at least ``--repeats`` calls and ``--min-seconds``. The figure is the CPU
time of the process per call (robust to the time a process waits for its core on a shared
machine; wall time is reported beside it), the ratio the median over rounds of the paired ratio
new / base. Rows: the default solve of M0, M1, M2 (clutching), M0's S(t) by jacfwd for 6
parameters with ROS34PW2, M0's reverse gradient, a vmapped M2 batch of 256, and a batch-64 step of
the M0 env core. Writes bench/results/regression.{json,md}.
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
min_s = float(sys.argv[2])
rows = {}

cpu, instr = {}, {}

import ctypes, os, struct
_libc = ctypes.CDLL(None, use_errno=True)

def _open_counters():
    # one user-space instruction counter (perf_event_open, PERF_COUNT_HW_INSTRUCTIONS) per thread
    # of this process (XLA's pools exist after the first call); [] where the kernel refuses
    attr = struct.pack("IIQQQQQIIQ", 0, 64, 1, 0, 0, 0, (1 << 5) | (1 << 6), 0, 0, 0)  # exclude kernel, hv
    buf = ctypes.create_string_buffer(attr, 64)
    fds = []
    for tid in os.listdir("/proc/self/task"):
        fd = _libc.syscall(298, buf, int(tid), -1, -1, 0)  # x86-64 perf_event_open
        if fd >= 0:
            fds.append(fd)
    return fds

def _count(fds):
    return sum(struct.unpack("Q", os.read(fd, 8))[0] for fd in fds)

def timed(name, fn):
    jax.block_until_ready(fn())
    fds = _open_counters()
    walls, cpus, ins = [], [], []
    start = time.perf_counter()
    while len(walls) < repeats or (time.perf_counter() - start < min_s and len(walls) < 400):
        n0 = _count(fds) if fds else 0
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        cpus.append(time.process_time() - c); walls.append(time.perf_counter() - t)
        if fds:
            ins.append(_count(fds) - n0)
    for fd in fds:
        os.close(fd)
    rows[name] = statistics.median(walls)
    cpu[name] = statistics.median(cpus)
    instr[name] = statistics.median(ins) if ins else None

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
print("ROWS" + json.dumps({"file": epcjax.__file__, "rows": rows, "cpu": cpu, "instr": instr}))
"""


def start_version(pythonpath: str | None, repeats: int, min_s: float, core: int) -> subprocess.Popen:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen(["taskset", "-c", str(core), sys.executable, "-c", WORKER, str(repeats), str(min_s)], env=env,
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
    ap.add_argument("--new", default=None, help="the later commit (default: this checkout)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=9, help="at least this many timed calls per row")
    ap.add_argument("--min-seconds", type=float, default=2.0,
                    help="and more calls (at most 400) until a row has run this long")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        wt = Path(tmp) / "base"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(wt), args.base], check=True,
                       capture_output=True)  # fmt: skip
        paths = {"base": str(wt), "new": None}
        if args.new is not None:
            paths["new"] = str(Path(tmp) / "new")
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", paths["new"], args.new], check=True,
                           capture_output=True)  # fmt: skip
        try:
            per = {"base": [], "new": []}
            for r in range(args.rounds):
                cores = {"base": r % 2, "new": 1 - r % 2}
                procs = {w: start_version(paths[w], args.repeats, args.min_seconds, cores[w])
                         for w in per}
                for which, proc in procs.items():
                    res = collect(proc, which)
                    assert (which == "base") == (str(wt) in res["file"]), (which, res["file"])
                    per[which].append({"wall": res["rows"], "cpu": res["cpu"], "instr": res["instr"]})
                    print(which, f"core {cores[which]}", json.dumps(res["rows"]), flush=True)
        finally:
            for p in paths.values():
                if p is not None:
                    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", p], capture_output=True)
    names = list(per["new"][0]["wall"])

    def summary(kind):
        """Per row: the median over rounds of each version's median, and the median and range over
        rounds of the paired ratio new / base (both versions ran at the same time in a round)."""
        out = []
        for n in names:
            b = [r[kind][n] for r in per["base"]]
            w = [r[kind][n] for r in per["new"]]
            ratios = [x / y for x, y in zip(w, b)]
            out.append(dict(row=n, base_s=statistics.median(b), new_s=statistics.median(w),
                            ratio=statistics.median(ratios), ratio_min=min(ratios), ratio_max=max(ratios)))
        return out

    rows, walls = summary("cpu"), summary("wall")
    counted = all(r["instr"][n] for w in per for r in per[w] for n in names)
    instrs = summary("instr") if counted else None
    lines = [f"# {args.new or 'This checkout'} against {args.base}, side by side (bench/regression.py)", "",
             f"{args.rounds} rounds of one fresh process per version running at the same time, each pinned to one "
             f"core (swapped every round); per row and round, the median of at least {args.repeats} calls (more, up "
             f"to 400, until the row has run {args.min_seconds:g} s) after a compile. Three measures per call: "
             "user-space instructions retired by all the process's threads (hardware counters, "
             "`perf_event_open`: independent of the machine's load), CPU time "
             "(`time.process_time`) and wall time. Each ratio is the median over rounds of the paired ratio "
             "new / base (both versions ran at the same time), with its range over rounds. Ratio <= 1.05: no "
             "regression beyond 5 %; the verdict is taken on the instruction counts where the kernel grants "
             "the counters, else on CPU time.", "",
             "| row | base CPU [s] | new CPU [s] | new / base (instructions) | instructions range over rounds | "
             "new / base (CPU) | CPU range over rounds | new / base (wall) |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for k, (r, w) in enumerate(zip(rows, walls)):
        ins, ins_range = "n/a", "n/a"
        if instrs:
            ins, ins_range = f"{instrs[k]['ratio']:.3f}", f"{instrs[k]['ratio_min']:.3f}-{instrs[k]['ratio_max']:.3f}"
        lines.append(f"| {r['row']} | {r['base_s']:.4f} | {r['new_s']:.4f} | {ins} | {ins_range} | {r['ratio']:.3f} | "
                     f"{r['ratio_min']:.3f}-{r['ratio_max']:.3f} | {w['ratio']:.3f} |")
    verdict = instrs or rows
    worst = max(verdict, key=lambda r: r["ratio"])
    lines += ["", f"Worst row ({'instructions' if instrs else 'CPU time'}): {worst['row']}, {worst['ratio']:.3f}; "
              + ("no row slower than the base by more than 5 %." if worst["ratio"] <= 1.05 else
                 "NOT met: a row is slower than the base by more than 5 %.")]
    write("regression", dict(machine=machine(), base=args.base, new=args.new, rounds=args.rounds, repeats=args.repeats, rows=verdict, cpu_rows=rows, wall_rows=walls,
                             instruction_rows=instrs,
                             per_round=per), "\n".join(lines) + "\n")  # fmt: skip


if __name__ == "__main__":
    main()

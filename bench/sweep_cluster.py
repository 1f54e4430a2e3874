"""Sweeps in process against sweeps on a local Dask cluster, and the compile cache on workers.

    python bench/sweep_cluster.py [--workers 2] [--m2-members 4096] [--m0-members 256] [--quick]

For M2 (m2-disengage-max, its whole 0.2 s) and M0 (disengage-both, its first 0.1 s by default: the
whole 0.7 s of 256 members would take many minutes here), side by side in one run: the same grid
sweep (Rodas5P, rtol 1e-6, 201 outputs) in this process and on a `distributed.LocalCluster` of
``--workers`` worker processes with one thread each, each writing its own Zarr store; first with
compilation (the in-process run fills a shared persistent compilation cache, the workers load
from it), then warm (everything compiled). The results must be equal bit for bit. Then, on a
fresh single-worker cluster each, the first chunk's time on a worker without the cache and with
it (its difference to a warm chunk is the compilation the worker paid); the scheduler's
overhead per task (trivial tasks); the store's cost per chunk (wall time minus solve time of
the warm in-process run). Writes bench/results/sweep_cluster.json and .md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import RESULTS, machine, write


def _noop(x):
    return x


def grids(m2_members: int, m0_members: int) -> dict:
    """Grids of the two models with about the requested number of members."""
    k = max(1, round(m2_members ** 0.25))
    j = max(1, round(m0_members ** 0.5))
    return {
        "m2": ("m2-disengage-max", {"V_d": np.geomspace(2e-4, 4e-3, k), "k_pst": np.linspace(1800.0, 2700.0, k),
                                    "A_pst": np.linspace(0.0204, 0.0250, k), "p_amb": np.linspace(0.95e5, 1.05e5, k)}),
        "m0": ("disengage-both", {"alpha": np.linspace(0.5, 0.7, j), "R_mag": np.linspace(1.0e7, 1.4e7, j)}),
    }  # fmt: skip


def bench_model(name, scenario, grid, chunk, workers, t1, tmp: Path) -> dict:
    import epcjax
    from distributed import Client

    from epcjax.analysis.sweep import local_cluster, sweep

    model = epcjax.make_model(name)
    cache = tmp / f"cache-{name}"
    kw = dict(grid=grid, chunk_size=chunk, t1=t1, progress=False)
    n = math.prod(len(v) for v in grid.values())
    row = {"model": name, "scenario": scenario, "members": n, "chunk_size": chunk, "t1": t1, "workers": workers}
    t = time.perf_counter()
    a = sweep(model, scenario, out=tmp / f"{name}-a.zarr", compile_cache=cache, **kw)
    row["in_process_first_s"] = time.perf_counter() - t
    t = time.perf_counter()
    a2 = sweep(model, scenario, out=tmp / f"{name}-a2.zarr", **kw)
    row["in_process_warm_s"] = time.perf_counter() - t
    row["n_chunks"], row["batch"], row["horizon_s"] = a.meta["n_chunks"], a.meta["chunk"], a.meta["t1"] - a.meta["t0"]
    row["store_s_per_chunk"] = (a2.meta["wall_s"] - a2.meta["solve_wall_s"]) / a2.meta["n_chunks"]
    row["failed"] = int((~a.ok).sum())
    t = time.perf_counter()
    with local_cluster(workers) as cluster, Client(cluster) as client:
        client.wait_for_workers(workers)
        row["cluster_start_s"] = time.perf_counter() - t
        t = time.perf_counter()
        d = sweep(model, scenario, out=tmp / f"{name}-d.zarr", client=client, compile_cache=cache, **kw)
        row["cluster_first_s"] = time.perf_counter() - t
        t = time.perf_counter()
        d2 = sweep(model, scenario, out=tmp / f"{name}-d2.zarr", client=client, **kw)
        row["cluster_warm_s"] = time.perf_counter() - t
    same = [np.array_equal(x.y, y.y, equal_nan=True) for x, y in ((a, d), (a, a2), (d, d2))]
    row["equal_bit_for_bit"] = bool(all(same) and np.array_equal(a.result_code, d.result_code))
    per_worker = {}
    for task in d2.meta["tasks"]:
        w = per_worker.setdefault(task["worker"], [0, 0.0])
        w[0] += row["batch"]
        w[1] += task["solve_s"]
    row["worker_members_per_s"] = [m / s for m, s in per_worker.values()]
    row["worker_first_chunk_s"] = [t["solve_s"] for t in d.meta["tasks"] if t["first"]]
    row["in_process_members_per_s_warm"] = n / row["in_process_warm_s"]
    row["cluster_members_per_s_warm"] = n / row["cluster_warm_s"]
    row["ratio_warm"] = row["in_process_warm_s"] / row["cluster_warm_s"]
    row["ratio_first"] = row["in_process_first_s"] / row["cluster_first_s"]
    # The first chunk on a fresh worker: without the cache, then with the cache the runs above filled.
    mesh = np.meshgrid(*grid.values(), indexing="ij")
    members = [dict(zip(grid, vals)) for vals in zip(*[m.reshape(-1) for m in mesh])]
    members = members[: 2 * row["batch"]]  # two chunks of the same batch size: the same executable
    saved = os.environ.get("EPCJAX_COMPILE_CACHE")
    for label, cc in (("no_cache", None), ("cache", cache)):
        # the worker process inherits this: off means no cache at all (not the default folder)
        os.environ["EPCJAX_COMPILE_CACHE"] = "0" if cc is None else "1"
        try:
            with local_cluster(1) as cluster, Client(cluster) as client:
                client.wait_for_workers(1)
                r = sweep(model, scenario, members=members, chunk_size=row["batch"], t1=t1, progress=False,
                          out=tmp / f"{name}-first-{label}.zarr", client=client, compile_cache=cc)  # fmt: skip
        finally:  # the caller's setting back, for the rows that follow
            if saved is None:
                os.environ.pop("EPCJAX_COMPILE_CACHE", None)
            else:
                os.environ["EPCJAX_COMPILE_CACHE"] = saved
        tasks = sorted(r.meta["tasks"], key=lambda s: s["chunk"])
        row[f"first_chunk_{label}_s"] = tasks[0]["solve_s"]
        row[f"warm_chunk_{label}_s"] = tasks[1]["solve_s"]
        row[f"compile_{label}_s"] = tasks[0]["solve_s"] - tasks[1]["solve_s"]
    return row


def scheduler_overhead(workers: int, n_tasks: int) -> float:
    from distributed import Client

    from epcjax.analysis.sweep import local_cluster

    with local_cluster(workers) as cluster, Client(cluster) as client:
        client.wait_for_workers(workers)
        client.gather(client.map(_noop, range(50), pure=False))  # warm up
        t = time.perf_counter()
        client.gather(client.map(_noop, range(n_tasks), pure=False))
        return (time.perf_counter() - t) / n_tasks


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--m2-members", type=int, default=4096)
    ap.add_argument("--m0-members", type=int, default=256)
    ap.add_argument("--m2-chunk", type=int, default=256)
    ap.add_argument("--m0-chunk", type=int, default=32)
    ap.add_argument("--m2-t1", type=float, default=None, help="horizon of M2 [s] (default: the scenario's)")
    ap.add_argument("--m0-t1", type=float, default=0.1,
                    help="horizon of M0 [s] (default 0.1: the valves switch on at 50 ms; the scenario runs 0.7 s)")
    ap.add_argument("--tasks", type=int, default=500, help="trivial tasks for the scheduler overhead")
    ap.add_argument("--quick", action="store_true", help="256 M2 and 16 M0 members, short horizons")
    ap.add_argument("--table-only", action="store_true", help="rebuild the .md from bench/results/sweep_cluster.json")
    args = ap.parse_args(argv)
    if args.table_only:
        payload = json.loads((RESULTS / "sweep_cluster.json").read_text())
        (RESULTS / "sweep_cluster.md").write_text(table(payload))
        return payload
    if args.quick:
        args.m2_members, args.m0_members, args.m2_chunk, args.m0_chunk = 256, 16, 64, 4
        args.m2_t1, args.m0_t1 = args.m2_t1 or 0.05, args.m0_t1 or 0.06
    mach = machine()
    tmp = Path(tempfile.mkdtemp(prefix="epcjax-sweep-cluster-"))
    rows = []
    try:
        for name, (scenario, grid) in grids(args.m2_members, args.m0_members).items():
            chunk = args.m2_chunk if name == "m2" else args.m0_chunk
            t1 = args.m2_t1 if name == "m2" else args.m0_t1
            rows.append(bench_model(name, scenario, grid, chunk, args.workers, t1, tmp))
            print(rows[-1], flush=True)
        overhead = scheduler_overhead(args.workers, args.tasks)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    payload = {"machine": mach, "workers": args.workers, "rows": rows, "scheduler_s_per_task": overhead,
               "tasks": args.tasks}  # fmt: skip
    write("sweep_cluster", payload, table(payload))
    return payload


def table(payload: dict) -> str:
    """The .md of a run (``--table-only`` rebuilds it from the .json)."""
    mach, rows, workers = payload["machine"], payload["rows"], payload["workers"]
    overhead = payload["scheduler_s_per_task"]
    L = [f"Sweeps in process and on a LocalCluster of {workers} worker processes (1 thread each), one run; "
         f"{mach['cpu']}, {mach['cores']} cores (shared), load {mach['load_avg_1min']:.1f} at the start, "
         f"{mach['date']}. Rodas5P rtol 1e-6, 201 outputs, Zarr stores. First: with compilation (the in-process "
         "run fills the shared compilation cache, the workers load from it); warm: all compiled.", ""]  # fmt: skip
    part = [r for r in rows if r["t1"] is not None]
    if part:
        why = (" (M0: the valves switch on at 50 ms and the chamber fills; the whole 0.7 s of 256 members would "
               "take many minutes on this machine)") if any(r["model"] == "m0" for r in part) else ""
        L += ["Short horizons: " + "; ".join(f"{r['model'].upper()} runs the first {r['horizon_s']:g} s of "
                                              f"{r['scenario']}" for r in part) + why + ".", ""]  # fmt: skip
    L += ["| model | members | chunks x batch | horizon | in process first / warm [s] | cluster first / warm [s] | "
          "in process / cluster (warm) | members/s warm: in process, cluster, per worker | bit for bit |",
          "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        hz = f"0-{r['horizon_s']:g} s" + (" (all)" if r["t1"] is None else " (part)")
        L.append(f"| {r['model'].upper()} | {r['members']} | {r['n_chunks']} x {r['batch']} | {hz} | "
                 f"{r['in_process_first_s']:.1f} / {r['in_process_warm_s']:.2f} | {r['cluster_first_s']:.1f} / "
                 f"{r['cluster_warm_s']:.2f} | {r['ratio_warm']:.2f} | {r['in_process_members_per_s_warm']:.0f}, "
                 f"{r['cluster_members_per_s_warm']:.0f}, "
                 + ", ".join(f"{x:.0f}" for x in r["worker_members_per_s"]) + f" | {r['equal_bit_for_bit']} |")  # fmt: skip
    L += ["", "First chunk on a fresh worker (a single-worker cluster each), without and with the shared "
          "compilation cache; compilation = first chunk - a warm chunk of the same size:", "",
          "| model | batch | first chunk, no cache [s] | first chunk, cache [s] | warm chunk [s] | "
          "compilation no cache / cache [s] |",
          "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        L.append(f"| {r['model'].upper()} | {r['batch']} | {r['first_chunk_no_cache_s']:.1f} | "
                 f"{r['first_chunk_cache_s']:.1f} | {r['warm_chunk_cache_s']:.2f} | {r['compile_no_cache_s']:.1f} / "
                 f"{r['compile_cache_s']:.1f} |")  # fmt: skip
    L += ["", f"Scheduler overhead: {1e3 * overhead:.2f} ms per task ({payload.get('tasks', 500)} trivial tasks on {workers} "
          "workers). Store (Zarr region writes of one chunk, warm in-process run, wall - solve time): "
          + ", ".join(f"{r['model'].upper()} {1e3 * r['store_s_per_chunk']:.1f} ms per chunk of {r['batch']}"
                      for r in rows) + "."]  # fmt: skip
    text = "\n".join(L) + "\n"
    if "load_avg_1min_end" in payload:
        text += f"\n1-min load average at the end: {payload['load_avg_1min_end']:.1f}.\n"
    return text


if __name__ == "__main__":
    main()

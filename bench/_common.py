"""Shared helpers of the benchmarks: machine description, timing, result files."""

from __future__ import annotations

import os
import platform
import statistics
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    import jax

    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.processor()
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "jax": jax.__version__,
            "backend": jax.default_backend(), "load_avg_1min": load,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}  # fmt: skip


def timed(fn, repeats: int = 5):
    """(first-call seconds, median of ``repeats`` further calls, last result)."""
    t = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - t)
    return first, statistics.median(walls), out


def write(name: str, payload: dict, table: str) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    try:  # the load at the end as well as at the start: the machine is shared
        payload["load_avg_1min_end"] = os.getloadavg()[0]
        table = table.rstrip("\n") + f"\n\n1-min load average at the end: {payload['load_avg_1min_end']:.1f}.\n"
    except OSError:
        pass
    from epcjax.io import dumps  # strict JSON (no NaN); imported here: the peers import this module without epcjax

    (RESULTS / f"{name}.json").write_text(dumps(payload) + "\n")
    (RESULTS / f"{name}.md").write_text(table)
    print(table)

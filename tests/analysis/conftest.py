"""Fixtures of the analysis tests and the background jobs that do their heavy solves.

Compilation dominates the cost here (5-40 s per distinct solve on this CPU), so the tests reuse
a few executables (one problem structure per model: the horizon and the tolerances are leaves,
the output-grid length is fixed; the forward-mode executable also serves the finite differences,
the identification data and every fit evaluation) and the solver-heavy blocks run as background
processes (`_worker.py`): M2, M0 (+ the 2-parameter identification), the M0 sensitivity
equation, M1 + the sharded sweeps (which must set ``XLA_FLAGS`` before JAX is imported), and the
sweeps on a local Dask cluster of two worker processes (which inherit the job's ``XLA_FLAGS``).
They start as soon as collection has selected a test that needs them (under pytest-xdist: when
the worker that runs this directory reaches its first test here), compile with XLA's backend
optimisation off, and are awaited by their tests, which run last; this process meanwhile runs
the stability tests and the cheap ones.

Tolerances. The derivatives are compared at a tight tolerance, Tsit5 rtol = atol = 1e-10 for
the autodiff methods and 1e-12 for the finite differences (h = 1e-4 |lambda|: truncation
~1e-8, solver noise ~1e-12/1e-4 = 1e-8), all M1/M2 runs non-stiff on these horizons. Errors are
measured like the normed index (4.40): |S_a - S_b| |lambda_k| / span(x_i), the error of the state
change per 100 % parameter change in units of the state's range.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

import epcjax

HERE = Path(__file__).parent
# The background jobs compile with XLA's backend optimisations off: 2x faster compilation, and
# their solves are short. (The main process cannot: importing epcjax starts the backend.)
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
# Background jobs: name -> (test-name prefixes that need it, extra environment).
WORKERS = {
    "m0": (("test_m0_",), {"XLA_FLAGS": FAST_COMPILE}),
    "m0_equation": (("test_m0_forward",), {"XLA_FLAGS": FAST_COMPILE}),
    "m2": (("test_m2_", "test_reverse_", "test_x_pst_", "test_save_"), {"XLA_FLAGS": FAST_COMPILE}),
    "sharding": (("test_sweep_sharded", "test_grid_is_labelled", "test_m1_"),
                 {"XLA_FLAGS": f"--xla_force_host_platform_device_count=2 {FAST_COMPILE}"}),
    "cluster": (("test_cluster_",), {"XLA_FLAGS": FAST_COMPILE}),
}
_JOBS: dict[str, tuple[subprocess.Popen, Path]] = {}


@pytest.hookimpl(trylast=True)  # after -k/-m deselection: start only what the selected tests need
def pytest_collection_modifyitems(session, config, items):
    if config.option.collectonly:
        return
    here = str(HERE) + os.sep
    names = [it.name for it in items if str(it.path).startswith(here)]  # this directory's tests only
    # The tests that wait for a background job run last (stable order otherwise), so that this
    # process does its own work while the jobs run instead of idling at the first wait.
    waits = tuple(p for prefixes, _ in WORKERS.values() for p in prefixes)
    items.sort(key=lambda it: str(it.path).startswith(here) and it.name.startswith(waits))
    _NEEDED[:] = [job for job, (prefixes, _) in WORKERS.items() if any(n.startswith(prefixes) for n in names)]
    # Under pytest-xdist every worker collects every test, but one worker runs this directory
    # (tests/conftest.py schedules it as one unit): that worker starts the jobs at its first test here.
    if not hasattr(config, "workerinput"):
        _start_jobs()


_NEEDED: list[str] = []


@pytest.fixture(autouse=True)
def _jobs_started():
    _start_jobs()


def _start_jobs() -> None:
    for job in _NEEDED:
        if job in _JOBS:
            continue
        env_extra = WORKERS[job][1]
        out = Path(tempfile.mkdtemp(prefix=f"epcjax-{job}-"))
        env = {**os.environ, **env_extra}
        log = open(out / "log.txt", "w")
        proc = subprocess.Popen([sys.executable, str(HERE / "_worker.py"), job, str(out)], env=env,
                                stdout=log, stderr=subprocess.STDOUT, cwd=str(HERE.parent.parent))  # fmt: skip
        _JOBS[job] = (proc, out)


def pytest_sessionfinish(session, exitstatus):
    """Stop background jobs that no test waited for (a failure with -x, an interrupt), then
    remove their scratch directories (keep them with EPCJAX_KEEP_TEST_JOBS=1)."""
    import shutil

    for proc, out in _JOBS.values():
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
        if not os.environ.get("EPCJAX_KEEP_TEST_JOBS"):
            shutil.rmtree(out, ignore_errors=True)


@pytest.fixture(scope="session")
def worker():
    """``worker(name)`` -> the JSON result of a background job (waits for it)."""

    @functools.cache
    def _get(name: str) -> dict:
        if name not in _JOBS:
            raise RuntimeError(f"background job {name!r} was not started (test not selected at collection?)")
        proc, out = _JOBS[name]
        rc = proc.wait(timeout=900)
        log = (out / "log.txt").read_text()
        if rc != 0:
            raise RuntimeError(f"background job {name} failed with exit code {rc}:\n{log[-4000:]}")
        res = json.loads((out / "result.json").read_text())
        res["_dir"] = str(out)
        return res

    return _get


@pytest.fixture(scope="session")
def m2():
    return epcjax.make_model("m2")

"""A sweep's chunks as Dask tasks (``dask.distributed``, the ``cluster`` extra).

The client submits one task per missing chunk (`run_chunk`, a plain top-level function of a
picklable `ChunkJob` and the chunk's members); the worker that runs it solves the chunk with the
vmapped solve on its local devices and writes the chunk's region of the store. A task is
idempotent: a chunk already marked done is not solved again, and a rerun rewrites the same
region with the same values, so Dask may rerun the task of a worker that died. The store is on a
file system that the client and every worker share.

Each worker process compiles the chunk solve once (every chunk has the same batch size); with
``compile_cache`` set, the workers keep their executables in JAX's persistent compilation cache
in that folder, and a worker that starts later loads them instead of compiling.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
import uuid

import numpy as np

from ..compile_cache import enable_compile_cache
from ..models.base import PlantModel
from ..solvers import SolverConfig
from ._sweep_plan import solve_chunk
from ._sweep_store import open_store

EXTRA = "pip install 'epcjax[cluster]'"
_SOLVED_HERE: set[str] = set()  # sweep keys this process has solved a chunk of (its first chunk compiles)


@dataclasses.dataclass(frozen=True)
class ChunkJob:
    """What every chunk task of one sweep shares: the problem to rebuild on the worker, the batch
    size, and the store (``format`` "zarr" or "npz" at ``store``)."""

    model: PlantModel
    scenario: str
    names: tuple[str, ...]
    t0: float
    t1: float
    n_save: int
    config: SolverConfig
    batch: int
    store: str
    format: str
    state_names: tuple[str, ...]
    key: str
    compile_cache: str | None = None


def run_chunk(job: ChunkJob, c: int, region: tuple[slice, ...], idx: np.ndarray, lam: np.ndarray) -> dict:
    """Solve chunk ``c`` (members ``idx`` with parameters ``lam`` (n, p)) and write it to the store.

    Returns a summary: chunk, solved (False where the chunk was already done), solve_s [s] (with
    the compilation on the worker's first chunk), task_s [s] (all of the task: setup, solve,
    store), first (this process's first chunk of the sweep), worker (address), pid, devices, and
    per failed member (index, result code, reason).
    """
    import jax

    start = time.perf_counter()
    if job.compile_cache:
        enable_compile_cache(job.compile_cache)
    store = open_store(job.format, job.store)
    summary = {"chunk": c, "worker": _worker_address(), "pid": os.getpid(), "solved": False, "solve_s": 0.0,
               "task_s": 0.0, "first": False, "devices": 0, "failed": []}  # fmt: skip
    if store.is_done(c):
        return summary
    from .sensitivity import make_problem

    problem = make_problem(job.model, job.scenario, job.names, t0=job.t0, t1=job.t1, n_save=job.n_save)
    first = job.key not in _SOLVED_HERE
    res = solve_chunk(problem, np.asarray(lam, dtype=float), job.batch, job.config, jax.devices())
    store.write(c, region, idx, res, job.state_names)
    _SOLVED_HERE.add(job.key)
    bad = np.flatnonzero(res["reason"] != "")
    failed = [(int(idx[k]), int(res["result_code"][k]), str(res["reason"][k])) for k in bad]
    summary.update(solved=True, solve_s=res["solve_s"], first=first, devices=res["devices"], failed=failed,
                   task_s=time.perf_counter() - start)  # fmt: skip
    return summary


def _worker_address() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return "local"


def _distributed():
    try:
        import distributed
    except ImportError as err:
        raise ImportError(f"running a sweep on Dask needs dask.distributed: {EXTRA}") from err
    return distributed


def connect(client, timeout: float = 10.0):
    """``(client, owned)``: a `distributed.Client` as given (owned False), or a new one connected to
    the scheduler at the address ``client`` (e.g. ``"tcp://10.0.0.5:8786"``; owned True).

    Raises ``ValueError`` for a malformed address or a ``timeout`` that is not a finite number
    > 0 [s], ``ConnectionError`` naming the address when no scheduler answers within ``timeout``,
    ``ImportError`` naming the extra to install when dask.distributed is missing.
    """
    distributed = _distributed()
    if isinstance(client, distributed.Client):
        return client, False
    if not isinstance(client, str) or not client.strip():
        raise ValueError(f"client must be a distributed.Client or a scheduler address like 'tcp://HOST:8786', "
                         f"got {client!r}")  # fmt: skip
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not math.isfinite(timeout) or timeout <= 0:
        raise ValueError(f"connect_timeout must be a finite number > 0 [s], got {timeout!r}")
    try:
        return distributed.Client(client, timeout=timeout, set_as_default=False), True
    except ValueError as err:
        raise ValueError(f"scheduler address {client!r} is not valid: {err}") from None
    except (OSError, TimeoutError) as err:
        raise ConnectionError(f"cannot reach the Dask scheduler at {client!r} within {timeout:g} s ({err})") from None


def local_cluster(n_workers: int, **kwargs):
    """A `distributed.LocalCluster` of ``n_workers`` worker processes with one thread each (one
    chunk at a time per worker), no dashboard and quiet logs; ``kwargs`` override these."""
    import logging

    distributed = _distributed()
    if isinstance(n_workers, bool) or not isinstance(n_workers, int) or n_workers < 1:
        raise ValueError(f"n_workers must be an integer >= 1, got {n_workers!r}")
    opts = {"n_workers": n_workers, "threads_per_worker": 1, "processes": True, "dashboard_address": None,
            "silence_logs": logging.ERROR, **kwargs}  # fmt: skip
    return distributed.LocalCluster(**opts)


def run_on_client(client, job: ChunkJob, chunks: list[tuple[int, tuple[slice, ...], np.ndarray, np.ndarray]],
                  progress: bool = True, desc: str = "sweep") -> dict:  # fmt: skip
    """Submit one `run_chunk` task per ``(c, region, idx, lam)`` and wait for all of them.

    Returns ``{"summaries": [...], "wall_s": ...}`` (one `run_chunk` summary per chunk, in
    completion order). Raises ``RuntimeError`` after every task has ended if any task failed
    (its exception chained), naming the chunks; the finished chunks stay in the store.
    """
    distributed = _distributed()
    token = uuid.uuid4().hex[:8]
    start = time.perf_counter()
    futures = {}
    for c, region, idx, lam in chunks:
        key = f"epcjax-sweep-{job.key[:8]}-{c:05d}-{token}"
        f = client.submit(run_chunk, job, c, region, idx, lam, key=key, pure=False)
        futures[f] = c
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(futures), desc=desc, unit="chunk")
    summaries, errors, n_failed = [], [], 0
    for f in distributed.as_completed(list(futures), raise_errors=False):
        if f.status == "finished":
            s = f.result()
            summaries.append(s)
            n_failed += len(s["failed"])
        else:
            errors.append((futures[f], f.exception()))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=n_failed)
    if bar is not None:
        bar.close()
    if errors:
        chunks_ = ", ".join(str(c) for c, _ in sorted(errors, key=lambda e: e[0])[:10])
        raise RuntimeError(f"{len(errors)} of {len(futures)} chunk tasks failed on the cluster (chunks {chunks_}; "
                           f"first: {errors[0][1]!r}); the store keeps the {len(summaries)} finished chunks and a "
                           "rerun solves the rest") from errors[0][1]  # fmt: skip
    return {"summaries": summaries, "wall_s": time.perf_counter() - start}

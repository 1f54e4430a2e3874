"""``epcjax sweep``: one scenario over a grid or a list of parameter sets, vmapped and sharded, in
this process or as Dask tasks (``--scheduler``, ``--local-workers``)."""

from __future__ import annotations

import argparse
import contextlib
import json
from pathlib import Path

from ._common import (UsageError, check_output_dir, existing_file, int_at_least, message_of, nonnegative_float,
                      positive_float, user_input)  # fmt: skip
from .sensitivity import add_solver_args, config_from


def register(sub) -> None:
    from ..scenarios import NAMES

    p = sub.add_parser(
        "sweep",
        help="Run a scenario over a parameter grid or list (vmap, chunks stored as they finish, sharded over "
        "all devices or run on a Dask cluster); writes a Zarr store, sweep.json and plots.",
        description="Grid axes: --grid NAME=lo:hi:n[:log] or NAME=v1,v2,... (repeatable; MODEL.md symbols). "
        "Or --members FILE.json with a list of {name: value}. Finished chunks go to the Zarr store "
        "OUT/sweep.zarr (one variable per state, dims [*axes, t], with units) as they finish; rerunning the "
        "same command solves only the missing chunks. --format npz writes OUT/chunks/, OUT/sweep.npz (y with "
        "dims [*axes, t, state]) instead; nc and mat also export OUT/sweep.nc or OUT/sweep.mat. Failed members "
        "are listed with their reason in OUT/sweep.json. Plots: OUT/sweep.png (the final value of --plot-state "
        "over the grid) and OUT/trajectories.png. --scheduler ADDRESS or --local-workers N run one Dask task "
        "per chunk (the cluster extra); the workers write to the store, so OUT must be on a file system they share.",
    )
    p.add_argument("--model", choices=("m0", "m1", "m2"), default="m2", help="model (default m2)")
    p.add_argument("--scenario", choices=NAMES, default="m2-disengage-max", help="scenario (default m2-disengage-max)")
    p.add_argument("--grid", action="append", default=[], metavar="NAME=SPEC", help="a grid axis (repeatable)")
    p.add_argument("--members", type=existing_file, default=None, help="JSON file: a list of {name: value} dicts")
    p.add_argument("--t0", type=nonnegative_float, default=None, help="start of the part of the scenario [s]")
    p.add_argument("--t1", type=positive_float, default=None, help="end time [s] (default: the scenario's horizon)")
    p.add_argument("--n-save", type=int_at_least(2), default=201, help="output grid points (default 201)")
    p.add_argument("--chunk-size", type=int_at_least(1), default=256, help="members per vmapped call (default 256)")
    p.add_argument("--sort-by", default=None, help="order members by this swept parameter (stiffness bucketing)")
    p.add_argument("--no-resume", action="store_true", help="ignore and delete the chunks already stored")
    p.add_argument("--plot-state", default="x_pst", help="state whose final value is plotted (default x_pst)")
    add_solver_args(p)
    p.add_argument("--out", default="epcjax-out/sweep", help="output directory (default epcjax-out/sweep)")
    p.add_argument("--format", choices=("zarr", "npz", "nc", "mat"), default="zarr",
                   help="zarr: the store OUT/sweep.zarr (default); npz: the NPZ files; nc, mat: the store plus "
                        "OUT/sweep.nc (netCDF-3) or OUT/sweep.mat (MATLAB)")  # fmt: skip
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run the chunks on the Dask cluster of this scheduler (e.g. tcp://HOST:8786)")  # fmt: skip
    where.add_argument("--local-workers", type=int_at_least(1), default=None, metavar="N",
                       help="run the chunks on a local Dask cluster of N worker processes")  # fmt: skip
    p.add_argument("--connect-timeout", type=positive_float, default=10.0,
                   help="seconds to wait for --scheduler (default 10)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _plots(res, out: Path, state: str) -> list[Path]:
    import numpy as np

    from ..plots import pyplot

    plt = pyplot()
    written = []
    final = res.state(state)[..., -1]
    final = np.where(res.ok, final, np.nan)
    fig, ax = plt.subplots(figsize=(6.5, 4.6))
    if len(res.axes) == 2 and res.axes[0] != "member":
        a, b = res.axes
        mesh = ax.pcolormesh(res.coords[b], res.coords[a], final, shading="nearest")
        fig.colorbar(mesh, ax=ax, label=f"{state}(t1)")
        ax.set_xlabel(b)
        ax.set_ylabel(a)
        bad = np.argwhere(~res.ok)
        if bad.size:
            ax.plot(res.coords[b][bad[:, 1]], res.coords[a][bad[:, 0]], "rx", label="failed")
            ax.legend()
    else:
        flat = final.reshape(-1)
        xs = np.asarray(res.coords[res.axes[0]]) if len(res.axes) == 1 else np.arange(flat.size)
        ax.plot(xs if xs.size == flat.size else np.arange(flat.size), flat, "o-")
        ax.set_xlabel(res.axes[0] if len(res.axes) == 1 else "member (flattened grid)")
        ax.set_ylabel(f"{state}(t1)")
        ax.grid(alpha=0.3)
    ax.set_title(f"{res.meta['model'].upper()} {res.meta['scenario']}: {state} at t1")
    fig.tight_layout()
    fig.savefig(out / "sweep.png", dpi=120)
    plt.close(fig)
    written.append(out / "sweep.png")
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ys = res.state(state).reshape(-1, res.t.size)
    ok = res.ok.reshape(-1)
    for k in range(min(ys.shape[0], 200)):
        ax.plot(res.t, ys[k], lw=0.7, color="k" if ok[k] else "r", alpha=0.5)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(state)
    ax.set_title(f"{min(ys.shape[0], 200)} of {ys.shape[0]} members (red: failed)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "trajectories.png", dpi=120)
    plt.close(fig)
    written.append(out / "trajectories.png")
    return written


def _read_members(path: str) -> list[dict]:
    try:
        members = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise UsageError(f"argument --members: cannot read {path!r} as JSON: {err}") from err
    if not (isinstance(members, list) and members and all(isinstance(m, dict) for m in members)):
        raise UsageError(f"argument --members: {path!r} must hold a non-empty JSON list of {{name: value}} objects")
    return members


@contextlib.contextmanager
def _dask_client(args):
    """None (a sweep in this process), a client of --scheduler, or one of a --local-workers cluster."""
    if args.scheduler is None and args.local_workers is None:
        yield None
        return
    from ..analysis.sweep import connect, local_cluster

    if args.scheduler is not None:
        try:
            client, _ = connect(args.scheduler, args.connect_timeout)
        except (ValueError, OSError, ImportError) as err:
            raise UsageError(f"argument --scheduler: {message_of(err)}") from err
        with client:
            yield client
        return
    try:
        from distributed import Client
    except ImportError as err:
        raise UsageError("argument --local-workers: running on Dask needs dask.distributed: "
                         "pip install 'epcjax[cluster]'") from err  # fmt: skip
    with local_cluster(args.local_workers) as cluster, Client(cluster) as client:
        yield client


def run(args: argparse.Namespace) -> int:
    import jax

    from .. import make_model
    from ..analysis.sweep import (StoreMismatchError, check_out, grid_from_spec, parameter_matrix, sweep,
                                  validate_members)  # fmt: skip
    from ..analysis.sensitivity import make_problem

    if bool(args.grid) == bool(args.members):
        raise UsageError("give --grid NAME=SPEC (one or more) or --members FILE.json")
    out = check_output_dir(args.out)
    with user_input("--grid"):
        grid = grid_from_spec(args.grid) if args.grid else None
    members = _read_members(args.members) if args.members else None
    with user_input("--grid" if grid else "--members"):
        names, lam = parameter_matrix(grid, members)
        model = make_model(args.model)
        validate_members(model, names, lam)
    if args.sort_by is not None and args.sort_by not in names:
        raise UsageError(f"argument --sort-by: must be one of the swept names {', '.join(names)}, got {args.sort_by!r}")
    if args.plot_state not in model.state_names:
        raise UsageError(f"argument --plot-state: must be one of {', '.join(model.state_names)}, got {args.plot_state!r}")
    with user_input():
        config = config_from(args)
        make_problem(model, args.scenario, names, t0=args.t0, t1=args.t1, n_save=args.n_save)
    store_format = "npz" if args.format == "npz" else "zarr"
    with user_input("--out"):
        target = check_out(out if store_format == "npz" else out / "sweep.zarr", store_format)
    n = lam.shape[0]
    with _dask_client(args) as client:
        if client is None:
            where = f"{len(jax.devices())} device(s) ({', '.join(str(d) for d in jax.devices())})"
        else:
            where = f"{len(client.scheduler_info().get('workers', {}))} Dask worker(s) of {client.scheduler.address}"
        print(f"{args.model.upper()} {args.scenario}: {n} members on {where}; chunks of at most {args.chunk_size}")
        try:
            res = sweep(model, args.scenario, grid=grid, members=members, t0=args.t0, t1=args.t1,
                        n_save=args.n_save, config=config, chunk_size=args.chunk_size, out=target,
                        format=store_format, resume=not args.no_resume, sort_by=args.sort_by,
                        progress=not args.no_progress, client=client,
                        compile_cache=jax.config.jax_compilation_cache_dir if client is not None else None)  # fmt: skip
        except StoreMismatchError as err:  # raised before anything is written
            raise UsageError(f"argument --out: {message_of(err)}") from err
    written = [target] if store_format == "zarr" else [out / "sweep.npz"]
    if store_format == "zarr":
        from ..io import write_json

        write_json(out / "sweep.json", res.summary())
    written.append(out / "sweep.json")
    if args.format == "nc":
        written.append(res.to_netcdf(out / "sweep.nc"))
    elif args.format == "mat":
        written.append(res.to_mat(out / "sweep.mat"))
    written += _plots(res, out, args.plot_state)
    m = res.meta
    solved = m["chunks_computed"] * m["chunk"]
    rate = solved / m["wall_s"] if m["wall_s"] > 0 and solved else float("nan")
    print(f"{res.result_code.size} members, {int((~res.ok).sum())} failed; {m['chunks_computed']} chunks solved, "
          f"{m['chunks_loaded']} loaded; {m['wall_s']:.2f} s (incl. compilation) = {rate:.1f} members/s")  # fmt: skip
    for f in res.failed()[:10]:
        print(f"  failed {f['values']}: {f['reason']} (t = {f['t_reached']:.4g} s)")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0

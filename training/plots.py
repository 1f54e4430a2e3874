"""Learning curves as PNG (through `epcjax.plots.save`, matplotlib's Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from epcjax.plots import save


def _pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def learning_curve(log: list[dict], path, title: str = "") -> Path:
    """Write the evaluation return (mean +/- std) over env steps of a training ``log`` (the rows
    of `training.ppo.train_ppo`/`training.apg.train_apg`; rows without an evaluation skipped) to
    ``path`` (PNG); returns the path."""
    plt = _pyplot()
    rows = [r for r in log if np.isfinite(r.get("eval_return_mean", np.nan))]
    x = np.array([r["env_steps"] for r in rows], float)
    m = np.array([r["eval_return_mean"] for r in rows])
    s = np.array([r["eval_return_std"] for r in rows])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(x, m, "o-", lw=1.2)
    ax.fill_between(x, m - s, m + s, alpha=0.2)
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    return save(fig, path, dpi=90)


def compare_curves(runs: dict, path, smc_return: float | None = None, title: str = "") -> Path:
    """Write the evaluation return over training wall time [s] of several runs ``{label: log.csv
    path}`` (missing files skipped), with ``smc_return`` as a horizontal line, to ``path`` (PNG);
    returns the path."""
    import csv

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, csv_path in runs.items():
        try:
            rows = list(csv.DictReader(open(csv_path)))
        except FileNotFoundError:
            continue
        rows = [r for r in rows if r["eval_return_mean"] not in ("", "nan")]
        x = np.array([float(r["wall_s"]) for r in rows])
        m = np.array([float(r["eval_return_mean"]) for r in rows])
        ax.plot(x, m, "o-", ms=3, lw=1.2, label=label)
    if smc_return is not None:
        ax.axhline(smc_return, color="k", ls="--", lw=1, label="SMC3 (held-out episodes)")
    ax.set_xlabel("training wall time [s] (incl. compilation)")
    ax.set_ylabel("evaluation return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save(fig, path, dpi=90)

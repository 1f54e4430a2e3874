"""Figures like the thesis': Fig. 3.4 (model comparison), Figs. 2.7-2.10 (valve and chamber states)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np


def pyplot():
    """matplotlib's pyplot on the non-interactive Agg backend (figures are written to files)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path: str | Path, dpi: int = 120, suptitle: str = "") -> Path:
    """Lay out, write (creating the folder) and close a figure; returns the path. Shared by every
    figure of the package, so that all of them are written the same way."""
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path


MODEL_STYLE = {"m0": dict(color="k", lw=1.6), "m1": dict(color="tab:blue", lw=1.2, ls="--"),
               "m2": dict(color="tab:red", lw=1.2, ls="-.")}  # fmt: skip
VALVE_COLOR = {"sl": "tab:red", "bl": "tab:green", "se": "tab:blue", "be": "tab:purple"}


def comparison_figure(cols_by_model: Mapping[str, Mapping[str, np.ndarray]], path: str | Path, title: str = "") -> Path:
    """p_ch and x_pst of several models on one scenario (like Fig. 3.4)."""
    plt = pyplot()
    fig, (ax_p, ax_x) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for name, c in cols_by_model.items():
        style = MODEL_STYLE.get(name, {})
        ax_p.plot(c["t"], c["p_ch"] / 1e5, label=name.upper(), **style)
        ax_x.plot(c["t"], c["x_pst"] * 1e3, label=name.upper(), **style)
    ax_p.set_ylabel("p_ch [bar]")
    ax_x.set_ylabel("x_pst [mm]")
    ax_x.set_xlabel("time [s]")
    ax_p.legend(loc="upper right")
    for ax in (ax_p, ax_x):
        ax.grid(alpha=0.3)
    if title:
        ax_p.set_title(title)
    return save(fig, path)


def valve_figure(cols: Mapping[str, np.ndarray], path: str | Path, title: str = "") -> Path:
    """u_term, i, v, x of the four valves (like Figs. 2.7, 2.9)."""
    plt = pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    rows = (("u_term", "u_term [V]", 1.0), ("i", "i [A]", 1.0), ("v", "v [m/s]", 1.0), ("x", "x [mm]", 1e3))
    for ax, (q, label, k) in zip(axes, rows):
        for j, color in VALVE_COLOR.items():
            key = f"{q}_{j}"
            if key in cols:
                ax.plot(cols["t"], np.asarray(cols[key]) * k, color=color, lw=1.0, label=f"SMV {j}")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", ncol=4, fontsize=8)
    axes[-1].set_xlabel("time [s]")
    if title:
        axes[0].set_title(title)
    return save(fig, path)


def chamber_figure(cols: Mapping[str, np.ndarray], path: str | Path, title: str = "") -> Path:
    """m_ch, p_ch, T_ch, v_pst, x_pst (like Figs. 2.8, 2.10); rows for the columns present."""
    plt = pyplot()
    rows = [("m_ch", "m_ch [g]", 1e3), ("p_ch", "p_ch [bar]", 1e-5), ("T_ch", "T_ch [K]", 1.0),
            ("v_pst", "v_pst [m/s]", 1.0), ("x_pst", "x_pst [mm]", 1e3)]  # fmt: skip
    rows = [r for r in rows if r[0] in cols]
    fig, axes = plt.subplots(len(rows), 1, figsize=(8, 1.9 * len(rows) + 1), sharex=True)
    for ax, (q, label, k) in zip(np.atleast_1d(axes), rows):
        ax.plot(cols["t"], np.asarray(cols[q]) * k, color="k", lw=1.2)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    if title:
        np.atleast_1d(axes)[0].set_title(title)
    return save(fig, path)

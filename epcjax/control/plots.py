"""Closed-loop figures like Figs. 5.14-5.17 (and 5.19-5.20): sigma_v with its limits, p_ch,
x_pst with x_ref, and the error with the +/-3 % band; valve characteristics like Figs. 5.10-5.11."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..plots import pyplot, save
from .base import X100

STYLE = {"LQ": dict(color="tab:blue"), "Hinf": dict(color="tab:green"), "SMC": dict(color="tab:red"),
         "SMCfull": dict(color="tab:orange"), "SMC1": dict(color="tab:blue"), "SMC2": dict(color="tab:green"),
         "SMC3": dict(color="tab:red"), "SMC4": dict(color="tab:purple"), "SMC1m1": dict(color="tab:blue"), "SMC3m1": dict(color="tab:red")}  # fmt: skip



def control_figure(results: dict, path, title: str = "") -> Path:
    """Four rows over time: sigma_v [kg/s] with sigma_min/max, p_ch [Pa], x_pst [%] with x_ref,
    error x_ref - x_pst [%] with the +/-3 % band."""
    plt = pyplot()
    fig, ax = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    first = True
    for name, r in results.items():
        c = r.columns
        st = dict(lw=1.0, **STYLE.get(name, {}))
        if first:
            ax[0].plot(c["t"], c["sigma_min"], "k--", lw=0.8, label="sigma_min, sigma_max")
            ax[0].plot(c["t"], c["sigma_max"], "k--", lw=0.8)
            ax[2].plot(c["t"], 100 * c["x_ref"] / X100, "k", lw=1.2, label="x_ref")
            first = False
        ax[0].plot(c["t"], c["sigma_v"], label=name, **st)
        ax[1].plot(c["t"], c["p_ch"], label=name, **st)
        ax[2].plot(c["t"], 100 * c["x_pst"] / X100, label=name, **st)
        ax[3].plot(c["t"], 100 * (c["x_ref"] - c["x_pst"]) / X100, label=name, **st)
    for b in (-3, 3):
        ax[3].axhline(b, color="k", ls=":", lw=0.8)
    ax[3].set_ylim(-5, 5)
    ax[0].set_ylabel("sigma_v [kg/s]")
    ax[1].set_ylabel("p_ch [Pa]")
    ax[2].set_ylabel("x_pst [%]")
    ax[3].set_ylabel("error [%]")
    ax[3].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(loc="upper right", fontsize=8, ncol=4)
    ax[2].legend(loc="upper right", fontsize=8, ncol=5)
    if title:
        ax[0].set_title(title)
    return save(fig, path, dpi=110)


def valve_characteristics_figure(lut, path, size: int, title: str = "") -> Path:
    """sigma_T/sigma_m versus t_s/T: left over Delta-p at the nominal 24 V, right over U_sup at
    the Delta-p nearest 5 bar (Figs. 5.10-5.11)."""
    plt = pyplot()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    duty, dp, U, r = (np.asarray(v) for v in (lut.duty, lut.dp, lut.U_sup, lut.ratio))
    j24 = int(np.argmin(np.abs(U - 24.0)))
    for i in range(len(dp)):
        a1.plot(duty, r[size, i, j24], label=f"dp = {dp[i] / 1e5:g} bar")
    i5 = int(np.argmin(np.abs(dp - 5e5)))
    for j in range(len(U)):
        a2.plot(duty, r[size, i5, j], label=f"U_sup = {U[j]:g} V")
    a1.set_title(f"U_sup = {U[j24]:g} V")
    a2.set_title(f"dp = {dp[i5] / 1e5:g} bar")
    for a in (a1, a2):
        a.set_xlabel("t_s / T")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    a1.set_ylabel("sigma_T / sigma_m")
    return save(fig, path, dpi=110, suptitle=title)

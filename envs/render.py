"""``render_mode="rgb_array"``: the recent trajectory as an RGB image (matplotlib, Agg)."""

from __future__ import annotations

import numpy as np

from epcjax.control.base import X100

VALVES = ("sl", "bl", "se", "be")


def trajectory_image(hist: list, model: str = "m1", size=(6.4, 4.8), dpi: int = 80) -> np.ndarray:
    """(H, W, 3) uint8: reference and stroke [% of X100], chamber pressure [bar], valve states.

    ``hist``: tuples (t [s], x_ref [m], x_pst [m], p_ch [Pa], on (4,), t_off (4,) [s], sigma [kg/s]).
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = Figure(figsize=size, dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1.2, 1]})
    if hist:
        t = np.array([h[0] for h in hist])
        xr = 100 * np.array([h[1] for h in hist]) / X100
        xp = 100 * np.array([h[2] for h in hist]) / X100
        p = np.array([h[3] for h in hist]) / 1e5
        on = np.array([h[4] for h in hist])
        t_off = np.array([h[5] for h in hist])
        ax[0].step(t, xr, "k", where="post", lw=1.0, label="x_ref")
        ax[0].plot(t, xp, "tab:red", lw=1.2, label="x_pst")
        ax[1].plot(t, p, "tab:blue", lw=1.0)
        if model == "m2":
            s = np.array([h[6] for h in hist])
            ax[2].step(t, 1e3 * s, "tab:green", where="post", lw=1.0)
            ax[2].set_ylabel("sigma_v [g/s]")
        else:
            duty = np.clip(t_off / 5e-3, 0, 1) * (on > 0.5)
            for j, v in enumerate(VALVES):
                ax[2].step(t, j + 0.8 * duty[:, j], where="post", lw=1.0, label=v)
            ax[2].set_yticks(range(4), VALVES)
            ax[2].set_ylabel("duty")
    ax[0].set_ylabel("stroke [%]")
    if hist:
        ax[0].legend(loc="upper right", fontsize=7)
    ax[1].set_ylabel("p_ch [bar]")
    ax[2].set_xlabel("t [s]")
    fig.suptitle(f"epcjax Clutch{model.upper()}", fontsize=9)
    fig.tight_layout()
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return img

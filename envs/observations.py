"""What the agent sees: the sensors (the measured outputs, with noise as a wrapper) and the
observation vector built from them.

A sensor maps the plant state to the measurement dict ``x`` (x_pst) [m], ``p`` (p_ch) [Pa],
``p_sup`` [Pa], ``U`` (U_sup) [V] and, where the plant models them (M0), ``i``: the four coil
currents [sl, bl, se, be] [A]. Sensors compose: ``UniformNoise(IdealSensor())`` is the env's.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from epcjax.control.base import X100

from .params import TS

# Table 2.7: sensor accuracy [% of range] x range -> the amplitude of uniform noise at noise = 1.
NOISE_AMPLITUDE = {"U_sup": 0.01 * 100.0, "i": 0.01 * 4.0, "p": 0.016 * 16e5, "x": 0.02 * 0.04}
P_REF = 1e5  # Pa: observation offset of the pressures
I_SCALE = 2.5  # A: observation scale of the valve currents
OBS_BOUND = 100.0  # every observation entry is clipped to [-OBS_BOUND, OBS_BOUND]
_BASE_NAMES = ("x_meas", "dx_meas", "p_ch", "p_sup", "U_sup")


class Sensor(eqx.Module):
    """Abstract: ``sensor(plant, y, key, params) -> meas`` (the dict of the module docstring).

    ``plant`` is the `PlantModel` of the episode, ``y`` its state (extra trailing entries, such
    as the env's valve meters, are ignored), ``params`` the `EnvParams`."""

    @abc.abstractmethod
    def __call__(self, plant, y, key, params) -> dict:
        """The measurement (pure)."""


class IdealSensor(Sensor):
    """The exact measured outputs (2.69)-(2.71): stroke and chamber pressure from the state, the
    supply pressure and voltage from the plant's disturbances, the coil currents on M0."""

    def __call__(self, plant, y, key, params) -> dict:
        names = plant.state_names
        d = plant.params.disturbances
        meas = dict(x=y[names.index("x_pst")], p=y[names.index("p_ch")], U=d.U_sup, p_sup=d.p_sup)
        if "i_sl" in names:
            meas["i"] = y[jnp.array([names.index(f"i_{v}") for v in ("sl", "bl", "se", "be")])]
        return meas


class UniformNoise(Sensor):
    """``inner`` plus uniform noise of ``params.noise`` x the Table 2.7 accuracies
    (`NOISE_AMPLITUDE`) on x, p_ch, U_sup and the currents (p_sup is exact).

    Draws u ~ U(-1, 1)^7 from ``key`` (x, p, U, then the four currents); ``inner`` gets a key
    folded from it, so the noise does not depend on what ``inner`` draws."""

    inner: Sensor

    def __call__(self, plant, y, key, params) -> dict:
        m = dict(self.inner(plant, y, jax.random.fold_in(key, 1), params))
        u = jax.random.uniform(key, (7,), minval=-1.0, maxval=1.0) * params.noise
        m["x"] = m["x"] + u[0] * NOISE_AMPLITUDE["x"]
        m["p"] = m["p"] + u[1] * NOISE_AMPLITUDE["p"]
        m["U"] = m["U"] + u[2] * NOISE_AMPLITUDE["U_sup"]
        if "i" in m:
            m["i"] = m["i"] + u[3:7] * NOISE_AMPLITUDE["i"]
        return m


def meas_vector(meas: dict) -> Float[Array, "4"]:
    """[x_pst m, p_ch Pa, p_sup Pa, U_sup V] of a measurement (`EnvState.meas`)."""
    return jnp.stack([meas["x"], meas["p"], meas["p_sup"], meas["U"]])


def meas_dict(vec) -> dict:
    """The inverse of `meas_vector` (without currents)."""
    return dict(x=vec[0], p=vec[1], p_sup=vec[2], U=vec[3])


def obs_names(n_preview: int, preview_stride: int, applied_names: tuple[str, ...], currents: bool,
              error_lowpass: float = 0.0) -> tuple[str, ...]:  # fmt: skip
    """The entries of `observe`'s vector, in order."""
    names = list(_BASE_NAMES)
    names += [f"ref_{j * preview_stride}" for j in range(n_preview)] + ["error"]
    names += [f"prev_{v}" for v in applied_names]
    if currents:
        names += ["i_sl", "i_bl", "i_se", "i_be"]
    if error_lowpass > 0:
        names += ["error_lowpass"]
    return tuple(names)


def measured_error(ref, k, meas: dict):
    """(x_ref(t_k) - x_meas)/X100 [-]: the tracking error the controller sees at t_k = k Ts, for
    the reference ``ref`` and the measurement ``meas`` at t_k (the observation's ``error`` entry,
    in float64)."""
    return (ref.value(jnp.asarray(k).astype(float) * TS) - meas["x"]) / X100


def lowpass_error(e_lowpass, e, tau: float):
    """One 5 ms update of the first-order low-pass tau dl/dt = e - l (time constant ``tau`` > 0
    [s]) of the measured tracking error: ``a e_lowpass + (1 - a) e`` with a = exp(-Ts/tau), the
    exact solution over the interval for ``e`` (the new sample, at t_{k+1}) held over it. A
    memoryless policy cannot integrate; this gives it the error's recent mean (a leaky integral
    scaled by 1/tau), built only from the measured stroke and the reference. A non-finite ``e``
    counts as 0, so that one bad sample does not stay in the filter."""
    a = jnp.exp(-TS / tau)
    return a * e_lowpass + (1.0 - a) * jnp.nan_to_num(e, nan=0.0, posinf=0.0, neginf=0.0)


def observe(state, meas: dict, n_preview: int, preview_stride: int, currents: bool,
            error_lowpass: float = 0.0) -> Float[Array, " o"]:  # fmt: skip
    """The observation (float32, every entry clipped to [-OBS_BOUND, OBS_BOUND], NaN -> 0):

    x/X100, 10 (x - x_prev)/X100 (velocity proxy), (p_ch - P_REF)/5 bar, (p_sup - 9.5 bar)/2.5 bar,
    (U_sup - 24 V)/8 V; the reference r_j/X100 at t_k + j stride Ts, j < n_preview; the error
    r_0/X100 - x/X100; ``state.prev_action``; with ``currents`` i/I_SCALE (zeros without a current
    measurement); with ``error_lowpass > 0`` ``state.e_lowpass`` (`lowpass_error`).
    ``state``: the `EnvState` at t_k (k, ref, x_prev, prev_action, e_lowpass).
    """
    t = state.k.astype(float) * TS
    tp = t + TS * preview_stride * jnp.arange(n_preview)
    r = state.ref.value(tp) / X100
    x = meas["x"] / X100
    parts = [
        jnp.stack([x, 10.0 * (meas["x"] - state.x_prev) / X100, (meas["p"] - P_REF) / 5e5,
                   (meas["p_sup"] - 9.5e5) / 2.5e5, (meas["U"] - 24.0) / 8.0]),
        r, jnp.stack([r[0] - x]), state.prev_action,
    ]  # fmt: skip
    if currents:
        parts.append(meas.get("i", jnp.zeros(4)) / I_SCALE)
    if error_lowpass > 0:
        parts.append(jnp.reshape(state.e_lowpass, (1,)))
    obs = jnp.clip(jnp.nan_to_num(jnp.concatenate(parts), nan=0.0), -OBS_BOUND, OBS_BOUND)
    return obs.astype(jnp.float32)

"""SMC on M2 (5.16)-(5.19): the sliding surface is reached, |s| <= Phi is kept, the error converges."""

from __future__ import annotations

import numpy as np
import pytest

from epcjax.control.smc import SlidingMode


@pytest.mark.parametrize("law", ["simple", "full"])
def test_smc_reaches_surface_and_tracks_step(smc_step_m2, smc_params, law):
    r = smc_step_m2[law]
    assert r.n_failed == 0
    iv = r.intervals
    t, s = iv["t"], iv["s"]
    phi = smc_params["phi"]
    after = t >= 0.05  # the step
    reached = np.nonzero(after & (np.abs(s) <= phi))[0]
    assert reached.size, "the sliding layer |s| <= Phi is never reached"
    t_reach = t[reached[0]]
    assert t_reach - 0.05 < 0.15, t_reach  # reaching phase shorter than 150 ms
    # tracking error converges: below 1 % of the 6 mm step in the last 0.2 s
    c = r.columns
    tail = c["t"] > 0.4
    assert np.max(np.abs(c["x_ref"][tail] - c["x_pst"][tail])) < 0.01 * 6e-3
    if law == "simple":
        # the simplified law keeps |s| <= Phi after the reaching phase (sampled at Ts)
        later = t >= t_reach
        assert np.max(np.abs(s[later])) <= phi, np.max(np.abs(s[later])) / phi


def test_smc_boundary_layer_poles_are_stable(smc_params):
    poles = SlidingMode(**smc_params).linear_poles()
    assert np.all(poles.real < 0)


def test_smc_rejects_bad_gains():
    with pytest.raises(ValueError, match="SlidingMode.lam must be > 0"):
        SlidingMode(lam=-1.0)

"""The orifice flow (2.28) on any finite input: no NaN in value or derivative."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from epcjax.physics import flow
from epcjax.smoothing import Smoothing

_finite = st.floats(min_value=-1e7, max_value=1e7, allow_nan=False, allow_infinity=False)


# densities of either sign, away from the subnormal range (XLA's CPU code flushes subnormal
# products to zero, so the exact comparison below would not hold there)
_rho = st.one_of(st.just(0.0), st.floats(1e-6, 50.0), st.floats(-50.0, -1e-6))


@settings(max_examples=60, deadline=None)
@given(p_up=_finite, rho_up=_rho, p_down=st.floats(1e3, 2e6))
def test_orifice_flow_is_finite_with_finite_gradient(p_up, rho_up, p_down):
    """A solver's trial stage may carry a negative pressure or mass: the flow is then 0 (no
    NaN), and so is its gradient, which keeps reverse-mode gradients through rejected steps
    finite (0 * NaN would poison them). Physical inputs keep sqrt(p rho) exactly."""
    if p_up == 0.0:
        p_up = 1.0
    sm = Smoothing()

    def sigma(args):
        return flow.orifice_flow(2e-6, args[0], args[1], p_down, 1.4, sm)

    x = jnp.asarray([p_up, rho_up])
    val, grad = jax.value_and_grad(sigma)(x)
    assert np.isfinite(float(val)) and np.all(np.isfinite(np.asarray(grad)))
    if p_up * rho_up <= 0 or p_up < p_down:
        assert float(val) == 0.0
    elif p_up > 0:
        expect = 2e-6 * np.sqrt(p_up * rho_up) * float(flow.psi(p_down / p_up, 1.4, sm))
        assert float(val) == np.float64(expect) or abs(float(val) - expect) <= 1e-12 * abs(expect)


@settings(max_examples=80, deadline=None)
@given(Pi=st.floats(0.0, 1.2), kappa=st.floats(1.1, 1.67))
def test_psi_is_the_printed_flow_function(Pi, kappa):
    """Psi against (2.28)/(2.45) written out in numpy: sqrt(2 kappa/(kappa-1) (Pi^(2/kappa) -
    Pi^((kappa+1)/kappa))) on [Pi_crit, 1], its maximum below Pi_crit (choked), 0 above 1; hard
    switches, so no smoothing band is involved."""
    sm = Smoothing(hard=True)
    crit = (2.0 / (kappa + 1.0)) ** (kappa / (kappa - 1.0))
    r = min(max(Pi, crit), 1.0)
    expect = np.sqrt(max(2.0 * kappa / (kappa - 1.0) * (r ** (2.0 / kappa) - r ** ((kappa + 1.0) / kappa)), 0.0))
    got = float(flow.psi(jnp.asarray(Pi), kappa, sm))
    assert abs(got - expect) <= 1e-12 + 1e-10 * expect

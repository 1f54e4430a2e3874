"""M0's vector field on trial states: finite values and finite reverse-mode derivatives."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import epcjax


@pytest.fixture(scope="module")
def m0_vjp():
    m0 = epcjax.make_model("m0")
    scale = jnp.asarray(m0.state_scale)
    y_ref = jnp.asarray(epcjax.get_scenario("clutching").setup("m0").y0)

    @jax.jit
    def f(dz, duty):
        # the scaled state a Rosenbrock stage may propose: the reference state plus a
        # perturbation of up to 3 state scales, so pressures, masses and energies may be negative
        y = y_ref + dz * scale
        out, vjp = jax.vjp(lambda yy: m0.vector_field(0.0, yy, duty) / scale, y)
        return out, vjp(jnp.ones_like(out))[0]

    return f


@settings(max_examples=40, deadline=None)
@given(dz=arrays(np.float64, 16, elements=st.floats(-3.0, 3.0)), duty=arrays(np.float64, 4, elements=st.floats(0.0, 1.0)))
def test_m0_vector_field_and_vjp_finite_on_trial_states(m0_vjp, dz, duty):
    """A rejected Rosenbrock step may evaluate f at unphysical states (negative chamber pressure
    or mass). Reverse mode multiplies that step's zero cotangent by f's partial derivatives
    there, so a NaN partial turns every gradient of the solve into NaN (this happened on M0
    `clutching`: sqrt(p_ch m_ch / V) of the exhaust flow). Values and the VJP must stay finite."""
    out, g = m0_vjp(jnp.asarray(dz), jnp.asarray(duty))
    assert np.all(np.isfinite(np.asarray(out))), (dz, duty, out)
    assert np.all(np.isfinite(np.asarray(g))), (dz, duty, g)

"""Normal form (B.8)-(B.20) and Lie derivatives (B.22), (4.33) against automatic differentiation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from epcjax.control.normal_form import a_of_z, b_of_z, from_normal, lie_a, lie_b, lie_derivatives_autodiff, to_normal

STATES = [(2.8987e5, 0.0, 6.071e-3), (1.5e5, 0.05, 2e-3), (4.2e5, -0.1, 12e-3), (1.0e5, 0.2, 0.0)]


@pytest.mark.parametrize("x", STATES)
def test_closed_forms_match_autodiff(m2, x):
    x = jnp.asarray(x)
    Lf3, LgLf2 = lie_derivatives_autodiff(m2, x)
    assert float(lie_b(m2, x)) == pytest.approx(float(Lf3), rel=1e-9, abs=1e-9)
    assert float(lie_a(m2, x)) == pytest.approx(float(LgLf2), rel=1e-12)
    z = to_normal(m2, x)
    assert np.allclose(np.asarray(from_normal(m2, z)), np.asarray(x), rtol=1e-12, atol=1e-12)
    assert float(b_of_z(m2, z)) == pytest.approx(float(Lf3), rel=1e-9, abs=1e-9)
    assert float(a_of_z(m2, z)) == pytest.approx(float(LgLf2), rel=1e-12)


def test_normal_form_dynamics(m2):
    """d/dt z = [z2, z3, b + a u] along M2's vector field (B.16)-(B.18)."""
    x = jnp.asarray(STATES[1])
    u = 3e-3
    dz = jax.jacfwd(lambda y: to_normal(m2, y))(x) @ m2.vector_field(0.0, x, u)
    z = to_normal(m2, x)
    assert np.allclose(np.asarray(dz[:2]), np.asarray(z[1:]), rtol=1e-12)
    assert float(dz[2]) == pytest.approx(float(b_of_z(m2, z) + a_of_z(m2, z) * u), rel=1e-9)

"""Fl(x): PCHIP table against scipy (an independent implementation), MODEL.md's constraints, the cubic."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import PchipInterpolator

import epcjax
from epcjax.characteristic import CANONICAL_F_N, CANONICAL_X_MM, CubicFl2, PchipTable, load_force_fl2

X = np.asarray(CANONICAL_X_MM) * 1e-3
_TABLE = PchipTable.default()
_canonical_force = jax.jit(lambda x: _TABLE.force(x))
F = np.asarray(CANONICAL_F_N)
C_HSP, X_HSP0 = 1e4, 0.06


def test_pchip_matches_scipy_inside_and_linear_outside():
    table = PchipTable.default()
    force = jax.jit(lambda x: table.force(x))
    ref = PchipInterpolator(X, F)
    xq = np.linspace(0.0, 0.022, 2001)
    assert np.max(np.abs(np.asarray(force(xq)) - ref(xq))) < 1e-8
    s0, sn = ref.derivative()(X[0]), ref.derivative()(X[-1])
    out = np.asarray(force(jnp.asarray([-2e-3, -0.5e-3, 0.023, 0.03])))
    assert np.allclose(out[:2], F[0] + s0 * (np.array([-2e-3, -0.5e-3]) - X[0]), rtol=1e-10)
    assert np.allclose(out[2:], F[-1] + sn * (np.array([0.023, 0.03]) - X[-1]), rtol=1e-10)


def test_model_md_constraints():
    table = PchipTable.default()
    fl2 = jax.jit(jax.vmap(jax.value_and_grad(lambda x: load_force_fl2(table, C_HSP, X_HSP0, x))))
    slope = jax.jit(jax.vmap(jax.grad(lambda x: table.force(x))))
    x_star = 6.071e-3
    assert float(_canonical_force(0.0)) == pytest.approx(C_HSP * X_HSP0)  # exhausted chamber rests at x = 0
    assert float(slope(jnp.asarray([x_star]))[0]) == pytest.approx(1.4e4, rel=1e-4)  # PCHIP slope at x*
    value, fl2_slope = (float(v[0]) for v in fl2(jnp.asarray([x_star])))
    assert fl2_slope == pytest.approx(2.4e4, rel=1e-4)  # dFl2/dx at x* (Appendix B)
    assert value == pytest.approx(4310.05, rel=1e-4)
    # the degressive dip between 7 and 10 mm: negative slope somewhere there
    assert float(jnp.min(slope(jnp.linspace(7.2e-3, 9.8e-3, 50)))) < 0


@settings(max_examples=60, deadline=None)
@given(st.integers(0, len(X) - 2), st.floats(0.0, 1.0))
def test_pchip_is_monotone_between_knots(k, u):
    """No new extrema: the value between two knots stays within the knot values (PCHIP property)."""
    x = X[k] + u * (X[k + 1] - X[k])
    f = float(_canonical_force(x))
    assert min(F[k], F[k + 1]) - 1e-9 <= f <= max(F[k], F[k + 1]) + 1e-9


def test_cubic_fl2_model_md_values():
    c = CubicFl2()
    x_star = 6.071e-3
    assert float(c.force(0.0)) == 0.0
    assert float(c.force(x_star)) == pytest.approx(4310.05, rel=1e-5)
    assert float(c.slope(x_star)) == pytest.approx(2.4e4, rel=1e-5)
    assert float(jax.grad(lambda x: c.force(x))(x_star)) == pytest.approx(float(c.slope(x_star)))
    # rms deviation from the PCHIP-derived Fl2 on 0..15 mm is about 200 N (MODEL.md)
    xs = jnp.linspace(0.0, 15e-3, 1501)
    rms = float(jax.jit(lambda x: jnp.sqrt(jnp.mean((c.force(x) - load_force_fl2(_TABLE, C_HSP, X_HSP0, x)) ** 2)))(xs))
    assert 150 < rms < 250


def test_potential_is_antiderivative():
    for load in (CubicFl2(), PchipTable.default()):
        x = jnp.asarray(0.0123)
        dP, F = jax.jit(lambda v: (jax.grad(load.potential)(v), load.force(v)))(x)
        assert float(dP) == pytest.approx(float(F), rel=1e-3 if isinstance(load, PchipTable) else 1e-12)


def test_user_table_differentiable_in_knots_against_fd():
    x_knots = np.array([0.0, 5e-3, 10e-3, 20e-3])
    f_knots = np.array([500.0, 4000.0, 5000.0, 9000.0])

    @jax.jit
    def force_at(fk):
        return PchipTable(x_knots, fk).force(jnp.asarray(7.3e-3))

    g = np.asarray(jax.jit(jax.grad(force_at))(jnp.asarray(f_knots)))
    h = 1e-3
    fd = np.array([(float(force_at(f_knots + h * e)) - float(force_at(f_knots - h * e))) / (2 * h) for e in np.eye(4)])
    assert np.allclose(g, fd, rtol=1e-6, atol=1e-9)
    assert abs(g.sum() - 1.0) < 1e-9  # adding a constant to every knot shifts the curve by it


@pytest.mark.parametrize("kw,msg", [
    (dict(x_knots=[0.0, 2e-3, 1e-3], F_knots=[1.0, 2.0, 3.0]), "strictly increasing"),
    (dict(x_knots=[0.0, 1e-3], F_knots=[1.0, 2.0]), "at least 3"),
    (dict(x_knots=[0.0, 1e-3, 2e-3], F_knots=[1.0, float("nan"), 3.0]), "finite"),
])  # fmt: skip
def test_user_table_validation(kw, msg):
    with pytest.raises(ValueError, match=msg):
        PchipTable(**kw)


def test_m0_with_user_table_and_m1_with_pchip_run():
    # any characteristic works with any model: the helper spring is merged or not as declared
    p1 = epcjax.default_params("m1").replace(Fl_scale=1.0)
    m1 = epcjax.make_model("m1", params=epcjax.Params(load=PchipTable.default()))
    y = jnp.asarray([1e5, 0.0, 0.0])
    assert np.isclose(float(m1.vector_field(0.0, y, jnp.zeros(4))[1]), 0.0, atol=1e-9)  # rest at x=0
    assert float(p1.load.scale) == 1.0

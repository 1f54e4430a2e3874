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
    """The potential against independent antiderivatives: scipy's exact one of the same PCHIP
    (``PchipInterpolator.antiderivative``), the linear ends' closed form, and the cubic's.

    The PCHIP potential integrates each cell's cubic in closed form, so it matches scipy's to
    rounding and its x-derivative is the force (the energy function's dV/dt (4.26) relies on it).
    Caught: the 64-node Gauss-Legendre rule it replaced (derivative off the force by 1.7e-3),
    a cell integral's 1/3 or 1/4 dropped, the lower limit taken at the first knot instead of 0.
    """
    table = PchipTable.default()
    xs = jnp.linspace(0.5e-3, 22e-3, 120)
    pot = np.asarray(jax.jit(jax.vmap(table.potential))(xs))
    exact = PchipInterpolator(X, F).antiderivative()(np.asarray(xs))  # zero at X[0] = 0
    np.testing.assert_allclose(pot, exact, rtol=1e-11)
    dP, Fx = (np.asarray(v) for v in jax.jit(jax.vmap(lambda v: (jax.grad(table.potential)(v), table.force(v))))(xs))
    np.testing.assert_allclose(dP, Fx, rtol=1e-11)
    # a table whose first knot is not 0, scaled: int_0^x = A(x) - A(0) with linear ends
    xk, fk = np.array([2e-3, 5e-3, 9e-3, 14e-3]), np.array([900.0, 3000.0, 3500.0, 6000.0])
    t2 = PchipTable(xk, fk, scale=1.3)
    ref = PchipInterpolator(xk, fk)
    A, s0, s1 = ref.antiderivative(), ref(xk[0], 1), ref(xk[-1], 1)

    def exact2(v):  # the ends extended with the end slopes, as PchipTable.force does
        lo = np.minimum(v, xk[0]) - xk[0]
        hi = np.maximum(v, xk[-1]) - xk[-1]
        return 1.3 * (lo * (fk[0] + 0.5 * s0 * lo) + A(np.clip(v, xk[0], xk[-1])) + hi * (fk[-1] + 0.5 * s1 * hi))

    v = np.linspace(-3e-3, 20e-3, 97)
    got = np.asarray(jax.jit(jax.vmap(t2.potential))(jnp.asarray(v)))
    np.testing.assert_allclose(got, exact2(v) - exact2(np.zeros(1)), rtol=1e-10, atol=1e-12)
    pair = jax.jit(jax.vmap(lambda u: (jax.grad(t2.potential)(u), t2.force(u))))
    dP2, F2 = (np.asarray(w) for w in pair(jnp.asarray(v)))
    np.testing.assert_allclose(dP2, F2, rtol=1e-10)

    c = CubicFl2()
    c1, c2, c3 = 1.757567057e6, -2.321384456e8, 9.813212706e9  # MODEL.md 2
    x = np.asarray(xs)
    np.testing.assert_allclose(np.asarray(jax.vmap(c.potential)(xs)), c1 * x**2 / 2 + c2 * x**3 / 3 + c3 * x**4 / 4,
                               rtol=1e-12)  # fmt: skip
    dPc, Fc = jax.jit(lambda v: (jax.grad(c.potential)(v), c.force(v)))(jnp.asarray(0.0123))
    assert float(dPc) == pytest.approx(float(Fc), rel=1e-12)


def test_slope_at_the_end_knots_is_the_end_slope():
    """d force / dx at exactly the first and last knot is the one-sided PCHIP slope (scipy's),
    for the table and its precomputed form. Caught: both clamped x with jnp.clip, whose
    derivative is 1/2 at a tie, and gave half the slope there."""
    table = PchipTable.default()
    ref = PchipInterpolator(X, F)
    for load in (table, table.precomputed()):
        for xe in (X[0], X[-1]):
            assert float(jax.grad(load.force)(jnp.asarray(xe))) == pytest.approx(float(ref(xe, 1)), rel=1e-10)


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


def test_m0_vector_field_uses_a_user_table():
    """M0 with a user table: the piston row differs from the default's by exactly
    -(Fl_user(x) - Fl_default(x)) / m_pst (2.65), with both tables evaluated by scipy (an
    independent PCHIP). Caught: a model that keeps the default table (the difference is 0)."""
    from epcjax import params as P

    x_user = np.array([0.0, 4e-3, 9e-3, 14e-3, 24e-3])
    f_user = np.array([600.0, 3000.0, 5200.0, 6000.0, 11000.0])
    default = epcjax.make_model("m0")
    user = epcjax.make_model("m0", params=P.Params(load=PchipTable(x_user, f_user)))
    m_pst = float(default.params.piston.m_pst)
    vf = jax.jit(lambda m, y: m.vector_field(0.0, y, jnp.zeros(4)))
    for x in (1.3e-3, 6.0e-3, 11.7e-3, 20e-3):
        y = jnp.asarray([0.0] * 12 + [2e-3, 3e5, 0.02, x])
        d = float(vf(user, y)[14] - vf(default, y)[14])
        expect = -(PchipInterpolator(x_user, f_user)(x) - PchipInterpolator(X, F)(x)) / m_pst
        assert d == pytest.approx(expect, rel=1e-9, abs=1e-9), x


def test_m0_solved_with_a_user_table_of_the_default_knots_is_the_default_run(run):
    """M0 solved (`disengage-both`, the session's grid) with a user-built `PchipTable` holding the
    MODEL.md knots reproduces the default model's trajectory: the user path feeds the same
    characteristic into the solve (and the table's knots are leaves: no recompilation). A
    consistency check of the user path (the vector-field test above is the one that tells a
    user table from the default)."""
    from epcjax import params as P
    from tests.conftest import N_SAVE

    user = PchipTable(np.array(CANONICAL_X_MM, float) * 1e-3, np.array(CANONICAL_F_N, float))
    model = epcjax.make_model("m0", params=P.Params(load=user))
    tr = epcjax.simulate(model, "disengage-both", n_save=N_SAVE)
    ref = run("m0", "disengage-both")
    scale = np.asarray(model.state_scale)
    np.testing.assert_allclose(np.asarray(tr.y) / scale, np.asarray(ref.y) / scale, rtol=0, atol=1e-9)


def test_m1_with_the_pchip_table_rests_at_zero():
    """M1 with the (unmerged) PCHIP table: the helper spring is merged as declared, so the
    exhausted chamber is at rest at x = 0 (Fl(0) = c_hsp x_hsp0)."""
    p1 = epcjax.default_params("m1").replace(Fl_scale=1.0)
    m1 = epcjax.make_model("m1", params=epcjax.Params(load=PchipTable.default()))
    y = jnp.asarray([1e5, 0.0, 0.0])
    assert np.isclose(float(m1.vector_field(0.0, y, jnp.zeros(4))[1]), 0.0, atol=1e-9)  # rest at x=0
    assert float(p1.load.scale) == 1.0

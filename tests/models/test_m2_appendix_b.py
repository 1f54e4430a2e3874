"""M2 against the closed forms of Appendix B and Chapter 4 (Jacobian, polynomial, Lie derivatives, energy)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import epcjax
from epcjax.characteristic import load_potential_fl2

X_STAR = jnp.asarray([2.8987e5, 0.0, 6.071e-3])  # (B.2)


@pytest.fixture(scope="module")
def m2():
    return epcjax.make_model("m2")


@pytest.fixture(scope="module")
def consts(m2):
    p = m2.params
    return dict(A=float(p.piston.A_pst), m=float(p.piston.m_pst), k=float(p.piston.k_pst), V_d=float(p.chamber.V_d),
                R=float(p.constants.R), T=float(p.disturbances.T_amb), p_amb=float(p.disturbances.p_amb))  # fmt: skip


@pytest.fixture(scope="module")
def lie(m2):
    """Jitted Lie derivatives of h = x_pst along f and g, by autodiff."""
    h = m2.h
    Lf = lambda fn: (lambda y: jnp.dot(jax.grad(fn)(y), m2.f(y)))  # noqa: E731
    Lg = lambda fn: (lambda y: jnp.dot(jax.grad(fn)(y), m2.g(y)))  # noqa: E731
    fns = {"h": h, "Lfh": Lf(h), "Lf2h": Lf(Lf(h)), "Lf3h": Lf(Lf(Lf(h))), "Lgh": Lg(h), "LgLfh": Lg(Lf(h)),
           "LgLf2h": Lg(Lf(Lf(h))), "f": m2.f, "Fl": m2.params.load.force, "dFl": m2.params.load.slope}  # fmt: skip
    return jax.jit(lambda y: {k: fn(y) if k not in ("Fl", "dFl") else fn(y[2]) for k, fn in fns.items()})


def test_x_star_is_equilibrium(m2, consts):
    f = np.asarray(m2.f(X_STAR))
    assert f[0] == 0.0 and f[2] == 0.0
    assert abs(f[1] * consts["m"]) < 0.2  # N; p* is given to 5 digits (+-5 Pa * A_pst = 0.11 N)


def test_jacobian_matches_b3_b4(m2, consts):
    c = consts
    A_num = np.asarray(jax.jacfwd(m2.f)(X_STAR))
    B_num = np.asarray(m2.g(X_STAR))
    V = c["V_d"] + c["A"] * float(X_STAR[2])
    dFl2 = 2.4e4  # Appendix B
    A_ref = np.array([[0.0, -float(X_STAR[0]) * c["A"] / V, 0.0],
                      [c["A"] / c["m"], -c["k"] / c["m"], -dFl2 / c["m"]],
                      [0.0, 1.0, 0.0]])  # fmt: skip
    B_ref = np.array([c["R"] * c["T"] / V, 0.0, 0.0])
    assert np.allclose(A_num, A_ref, rtol=1e-5, atol=1e-12)
    assert np.allclose(B_num, B_ref, rtol=1e-12)


def test_characteristic_polynomial_4_18_to_4_21(m2, consts):
    c = consts
    A_num = np.asarray(jax.jacfwd(m2.f)(X_STAR))
    a = np.poly(A_num)  # [1, a1, a2, a3]
    V = c["V_d"] + c["A"] * float(X_STAR[2])
    a1 = c["k"] / c["m"]
    a2 = (2.4e4 + float(X_STAR[0]) * c["A"] ** 2 / V) / c["m"]
    assert a[1] == pytest.approx(a1, rel=1e-10)
    assert a[2] == pytest.approx(a2, rel=1e-5)
    assert abs(a[3]) < 1e-9 * a2  # a3 = 0: one pole at the origin (4.21)
    assert 2.4e4 + float(X_STAR[0]) * c["A"] ** 2 / V > 0  # criterion (4.25) holds at x*


states = st.tuples(st.floats(1.2e5, 8e5), st.floats(-0.3, 0.3), st.floats(0.0, 0.016))


@given(states)
def test_relative_degree_three_and_4_33(lie, consts, s):
    y = jnp.asarray(s)
    L = {k: float(v) if v.ndim == 0 else v for k, v in lie(y).items()}
    assert abs(L["Lgh"]) < 1e-12  # (4.31)
    assert abs(L["LgLfh"]) < 1e-12  # (4.32)
    c = consts
    expect = c["R"] * c["T"] * c["A"] / ((c["V_d"] + float(y[2]) * c["A"]) * c["m"])  # (4.33)
    assert L["LgLf2h"] == pytest.approx(expect, rel=1e-10)


@given(states)
def test_normal_form_b8_to_b20(lie, consts, s):
    y = jnp.asarray(s)
    L = lie(y)
    c = consts
    z1, z2, z3 = float(L["h"]), float(L["Lfh"]), float(L["Lf2h"])
    assert z1 == float(y[2]) and z2 == pytest.approx(float(y[1]), abs=1e-15)  # (B.8), (B.9)
    assert z3 == pytest.approx(float(L["f"][1]), rel=1e-12, abs=1e-9)  # (B.10)
    Fl, dFl = float(L["Fl"]), float(L["dFl"])
    V = c["V_d"] + z1 * c["A"]
    # (B.13): the inverse transformation recovers p_ch
    p_back = c["p_amb"] + (z3 * c["m"] + c["k"] * z2 + Fl) / c["A"]
    assert p_back == pytest.approx(float(y[0]), rel=1e-10)
    b = (-z2 * dFl / c["m"] - c["k"] * z3 / c["m"]
         - c["A"] * (c["m"] * z3 + c["A"] * c["p_amb"] + c["k"] * z2 + Fl) * z2 / (V * c["m"]))  # (B.19)
    a = c["R"] * c["T"] * c["A"] / (V * c["m"])  # (B.20)
    assert float(L["Lf3h"]) == pytest.approx(b, rel=1e-8, abs=1e-6 * (abs(b) + 1.0))
    assert float(L["LgLf2h"]) == pytest.approx(a, rel=1e-10)


def _energy(m2, y):
    """(4.26) with u = 0: kinetic + spring potential + isothermal gas free energy relative to p_amb."""
    p = m2.params
    pch, v, x = y[0], y[1], y[2]
    V = p.chamber.V_d + p.piston.A_pst * x
    pa = p.disturbances.p_amb
    gas = V * (pch * jnp.log(pch / pa) - pch + pa)
    spring = load_potential_fl2(p.load, p.piston.c_hsp, p.piston.x_hsp0, x)
    return 0.5 * p.piston.m_pst * v**2 + spring + gas


@pytest.fixture(scope="module")
def energy_rate(m2):
    return jax.jit(lambda y: jnp.dot(jax.grad(lambda yy: _energy(m2, yy))(y), m2.f(y)))


@given(states)
def test_energy_rate_4_28(energy_rate, consts, s):
    y = jnp.asarray(s)
    assert float(energy_rate(y)) == pytest.approx(-consts["k"] * float(y[1]) ** 2, rel=1e-8, abs=1e-9)


def test_energy_nonincreasing_along_trajectory(m2, consts):
    """With u = 0 the energy falls monotonically, by exactly the damping work int k v^2 dt."""
    tr = epcjax.solve(m2, epcjax.MassFlowSchedule.constant(0.0), jnp.asarray([3.2e5, 0.0, 2e-3]), 0.3,
                      n_save=3001, config=epcjax.SolverConfig(rtol=1e-10, atol=1e-10))  # fmt: skip
    E = np.asarray(jax.jit(jax.vmap(lambda y: _energy(m2, y)))(tr.y))
    assert np.all(np.diff(E) <= 1e-9 * abs(E[0]))
    v = np.asarray(tr.state("v_pst"))
    dissipated = np.trapezoid(consts["k"] * v**2, np.asarray(tr.t))
    assert dissipated > 1.0  # J: the piston really moved
    assert E[0] - E[-1] == pytest.approx(dissipated, rel=1e-3)

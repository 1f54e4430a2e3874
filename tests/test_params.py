"""Parameters: defaults, validation, addressing by MODEL.md symbol, differentiability, vmap."""

import math
import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import epcjax
from epcjax import params as P

# One representative per category the issue names, with its address.
MUST_BE_POSITIVE = {
    "mass": ["m_pst", "m_s", "m_b"],
    "area": ["A_pst", "A_ht"],
    "volume": ["V_d"],
    "stiffness": ["c_hsp", "c_pst", "s_s", "c_v"],
    "resistance": ["R_s", "R_b", "r_DS", "R_mag"],
    "turns": ["N_s", "N_b"],
    "temperature": ["T_sup", "T_amb"],
    "pressure": ["p_sup", "p_amb"],
}
ALL_POSITIVE = [n for names in MUST_BE_POSITIVE.values() for n in names]


def test_defaults_match_model_md():
    p = epcjax.default_params("m0")
    expect = {"A_pst": 0.0227, "V_d": 5.5982e-4, "m_pst": 9.3922, "k_pst": 2251.3825, "mu_pst": 0.1391,
              "c_hsp": 1e4, "x_hsp0": 0.06, "k_ht": 8.25, "A_ht": 0.0689, "d_s": 0.0015, "d_b": 0.0035,
              "N_s": 600, "N_b": 910, "R_s": 11.3, "R_b": 9.1, "alpha": 0.6, "R_mag": 1.2e7, "c_v": 1e7,
              "k_v": 30, "k_cv": 400, "x_lim2_s": 0.8e-3, "x_lim2_b": 1.0e-3, "U_sup": 24, "p_sup": 9.5e5,
              "T_sup": 293, "p_amb": 1e5, "T_amb": 293, "kappa": 1.4, "R": 287.14, "r_DS": 0.071, "U_BR": 71,
              "k_cpst": 3e4, "x_lim1_pst": -1e-3, "x_lim2_pst": 25e-3, "u_fr": 1e4}  # fmt: skip
    for name, value in expect.items():
        assert float(P.get(p, name)) == pytest.approx(value, rel=1e-12), name
    assert float(P.get(p, "mu0")) == pytest.approx(4e-7 * math.pi)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(ALL_POSITIVE), st.floats(max_value=0.0, allow_nan=False, allow_infinity=False))
@example("m_s", -1.0)
@example("m_b", 0.0)
@example("R_s", -1.0)
@example("N_b", 0.0)
@example("s_s", -1.0)
def test_nonpositive_physical_parameter_raises_naming_it(name, bad):
    p = epcjax.default_params()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", P.IC2Warning)
        with pytest.raises(ValueError) as err:
            P.replace(p, **{name: bad})
    msg = str(err.value)
    # the whole symbol, delimited (``m_s`` must not pass on a message naming ``m_pst`` or ``m_b``,
    # nor ``R_s`` on one naming the gas constant ``R``), and for a per-size valve symbol the valve.
    # Caught: the valve checks run without their size (messages ``Valve.m must be > 0``: every
    # ``*_s``/``*_b`` name fails) and the sizes swapped (``m_s`` reported as ``m_b``).
    assert re.search(rf"(?<![A-Za-z0-9_]){re.escape(name)}(?![A-Za-z0-9_])", msg), msg
    assert "> 0" in msg
    if name in ("m_s", "s_s", "R_s", "N_s"):
        assert "small valve" in msg, msg
    if name in ("m_b", "R_b", "N_b"):
        assert "big valve" in msg, msg


@pytest.mark.parametrize("ctor,field", [(P.Piston, "m_pst"), (P.Chamber, "V_d"), (P.Disturbances, "T_amb"),
                                        (P.PowerStage, "r_DS")])  # fmt: skip
def test_constructor_validates(ctor, field):
    with pytest.raises(ValueError, match=field):
        ctor(**{field: -1.0})


def test_nan_parameter_raises():
    with pytest.raises(ValueError, match="finite"):
        P.Piston(k_pst=float("nan"))


def test_ic2_warns_and_strict_raises():
    with pytest.warns(P.IC2Warning, match="U_sup"):
        d = P.Disturbances(U_sup=40.0)
    with pytest.raises(ValueError, match="IC2"):
        d.check_ic2(strict=True)


def test_names_get_replace_roundtrip():
    p = epcjax.default_params()
    for name in P.names():
        v = P.get(p, name)
        q = P.replace(p, **{name: v})
        assert np.all(np.asarray(P.get(q, name)) == np.asarray(v)), name
    q = P.replace(p, alpha=0.5)
    assert float(q.small.alpha) == float(q.big.alpha) == 0.5
    with pytest.raises(KeyError, match="unknown parameter"):
        P.get(p, "no_such_parameter")


def test_every_parameter_is_a_differentiable_leaf():
    """d(vector field)/d(parameter) is finite for every addressable parameter (and nonzero for most)."""
    model = epcjax.make_model("m0")
    y = jnp.asarray([1.0, 0.1, 2e-4, 1.2, 0.1, 3e-4, 0.5, 0.0, 1e-4, 0.3, 0.0, 1e-4, 2e-3, 2.5e5, 0.05, 8e-3])
    md = jnp.asarray([1.0, 1.0, 0.0, 0.0])

    def f(values):
        p = P.replace(model.params, **values)
        return model.__class__(params=p, smoothing=model.smoothing).vector_field(0.0, y, md)

    names = [n for n in P.names() if n not in P._SHARED_VALVE]  # per-size names cover the aliases
    values = {n: P.get(model.params, n) for n in names}
    jac = jax.jit(jax.jacfwd(f))(values)
    for n in names:
        assert np.all(np.isfinite(np.asarray(jac[n]))), n
    zero = {n for n in names if not np.any(np.asarray(jac[n]) != 0)}
    # exactly the parameters of modes this state is not in: no valve or piston at a stop, and
    # M1's friction steepness (not used by M0)
    assert zero == {"x_lim2_s", "x_lim2_b", "c_v_s", "c_v_b", "k_cv_s", "k_cv_b", "c_pst", "k_cpst",
                    "x_lim1_pst", "x_lim2_pst", "u_fr"}  # fmt: skip


def test_vmap_over_parameters():
    model = epcjax.make_model("m2")
    A = jnp.linspace(0.02, 0.025, 5)
    y = jnp.asarray([2.8987e5, 0.0, 6.071e-3])

    def f(a):
        m = model.__class__(params=P.replace(model.params, A_pst=a), smoothing=model.smoothing)
        return m.vector_field(0.0, y, 0.0)

    out = jax.vmap(f)(A)
    assert out.shape == (5, 3) and np.all(np.isfinite(np.asarray(out)))
    assert len(set(np.asarray(out[:, 1]).round(6))) == 5  # the piston acceleration depends on A_pst

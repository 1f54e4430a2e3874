"""The arrow inverse of the Rosenbrock solvers (``linear_solver="arrow"``): W^-1 formed block by
block where the Jacobian's sparsity declares an arrow structure (M0: four valve blocks coupled
through the chamber and the piston)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import epcjax
from epcjax.models.base import Sparsity
from epcjax.solvers._linalg import arrow_inverse, auto_inverse, quadrature_inverse, small_inverse

M0_SPARSITY = epcjax.make_model("m0").jacobian_sparsity()


def _arrow_matrix(sp: Sparsity, seed: int, diag: float, lanes: int = 8):
    """Random matrices with ``sp``'s pattern plus a diagonal shift (W = I / (h gamma) - J)."""
    P = sp.pattern | np.eye(sp.pattern.shape[0], dtype=bool)
    rng = np.random.default_rng(seed)
    return rng.normal(size=(lanes, *P.shape)) * P + diag * np.eye(P.shape[0])


def _permuted(sp: Sparsity, perm: np.ndarray) -> Sparsity:
    """``sp`` with its states reordered: state ``perm[i]`` becomes state i."""
    where = np.argsort(perm)
    return Sparsity(sp.pattern[np.ix_(perm, perm)], sp.color[perm], border=tuple(int(where[b]) for b in sp.border))


@functools.cache
def _arrow_fn(variant: str):
    """(sparsity, jitted vmapped `arrow_inverse`), compiled once per pattern: M0's, the metered one
    (20 states, the meters join the border), or M0's with its states shuffled (blocks and border
    interleaved: the inverse permutes into block order and back)."""
    sp = {"m0": M0_SPARSITY, "metered": M0_SPARSITY.with_rows_like(13, 4),
          "shuffled": _permuted(M0_SPARSITY, np.random.default_rng(3).permutation(16))}[variant]  # fmt: skip
    return sp, jax.jit(jax.vmap(lambda w: arrow_inverse(w, sp.blocks, np.asarray(sp.border))))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), diag=st.floats(0.5, 1e4), variant=st.sampled_from(["m0", "metered", "shuffled"]))
def test_arrow_inverse_is_the_inverse(seed, diag, variant):
    """Against LAPACK's dense inverse (numpy), on M0's pattern, on the metered one (20 states: the
    four meters join the border) and on M0's with its states shuffled, for diagonal shifts from
    below the entries' scale (no dominance) to a stiff step's. Caught: a block's Schur term with
    the wrong sign or block order (errors of order 1), the bottom-left block without S^-1, the
    permutation back into the states' order left out."""
    sp, fn = _arrow_fn(variant)
    W = _arrow_matrix(sp, seed, diag)
    got = np.asarray(fn(jnp.asarray(W)))
    ref = np.linalg.inv(W)
    cond = np.linalg.cond(W)
    for g, r, c in zip(got, ref, cond):
        assert np.max(np.abs(g - r)) <= 1e-13 * c * np.max(np.abs(r)), (np.max(np.abs(g - r)), c)


def _primitives(jaxpr) -> set[str]:
    """The primitives of a jaxpr and of the jaxprs inside it (a jitted call's, a loop's)."""
    out = set()
    for eqn in jaxpr.eqns:
        out.add(eqn.primitive.name)
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    out |= _primitives(inner)
    return out


@functools.cache
def _auto_fn(meters: str):
    """(sparsity, jitted vmapped `auto_inverse`): M0, or M0 with four meters last (the env's) or first."""
    sp = M0_SPARSITY if meters == "none" else M0_SPARSITY.with_rows_like(13, 4)
    if meters == "first":
        sp = _permuted(sp, np.r_[16:20, 0:16])
    return sp, jax.jit(jax.vmap(lambda w: auto_inverse(w, sp)))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), log_shift=st.floats(-0.3, 4.0), meters=st.sampled_from(["none", "last", "first"]))
def test_the_default_inverse_of_m0_is_exact_and_structured(seed, log_shift, meters):
    """``linear_solver="auto"`` (the default) on M0 (16 states) and on a metered M0 (20: four
    meters that feed no rate, last as in the env, or first): the inverse of LAPACK to rounding,
    formed without a factorisation (no ``lu`` in its program: the arrow's blocks, and with meters
    those split off first, then the arrow). Caught: the rest's border indices not renumbered
    after the meters are removed, a path that falls back to LAPACK."""
    sp, fn = _auto_fn(meters)
    W = _arrow_matrix(sp, seed, 10.0**log_shift)
    got = np.asarray(fn(jnp.asarray(W)))
    ref = np.linalg.inv(W)
    for g, r, c in zip(got, ref, np.linalg.cond(W)):
        assert np.max(np.abs(g - r)) <= 1e-13 * c * np.max(np.abs(r)), (np.max(np.abs(g - r)), c)
    prims = _primitives(jax.make_jaxpr(lambda w: auto_inverse(w, sp))(jnp.asarray(W[0])).jaxpr)
    assert not prims & {"lu", "triangular_solve", "custom_linear_solve"}, prims


@pytest.mark.parametrize("meters", ["none", "last"])
def test_the_default_inverse_is_differentiated_as_an_inverse(meters):
    """Forward and reverse derivatives of the default inverse (M0, metered M0): d(W^-1) =
    -W^-1 dW W^-1 and its transpose, against numpy on random W and directions (the rule that
    replaces the derivative of the closed forms' arithmetic: same values, a smaller program).
    Caught: the tangent's sign, the factors in the wrong order (W^-1 dW W^-1 is not symmetric)."""
    sp, _ = _auto_fn(meters)
    rng = np.random.default_rng(7)
    W = _arrow_matrix(sp, 7, 30.0, lanes=1)[0]
    dW = rng.normal(size=W.shape) * (sp.pattern | np.eye(W.shape[0], dtype=bool))
    G = rng.normal(size=W.shape)
    Wi = np.linalg.inv(W)
    fn = jax.jit(lambda w: auto_inverse(w, sp))
    _, tangent = jax.jvp(fn, (jnp.asarray(W),), (jnp.asarray(dW),))
    np.testing.assert_allclose(np.asarray(tangent), -Wi @ dW @ Wi, rtol=1e-9, atol=1e-12 * np.abs(Wi).max() ** 2)
    (cot,) = jax.vjp(fn, jnp.asarray(W))[1](jnp.asarray(G))
    np.testing.assert_allclose(np.asarray(cot), -Wi.T @ G @ Wi.T, rtol=1e-9, atol=1e-12 * np.abs(Wi).max() ** 2)


def testsmall_inverses_in_closed_form():
    rng = np.random.default_rng(1)
    for b in (1, 2, 3, 4):
        M = rng.normal(size=(50, b, b)) + 2.0 * np.eye(b)
        np.testing.assert_allclose(np.asarray(small_inverse(jnp.asarray(M))), np.linalg.inv(M), rtol=1e-10, atol=1e-12)


@functools.cache
def _quadrature_fn(quadrature: tuple):
    return jax.jit(jax.vmap(lambda w: quadrature_inverse(w, quadrature)))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), log_shift=st.floats(-2.0, 6.0), interleaved=st.booleans())
def test_quadrature_inverse_is_the_dense_inverse(seed, log_shift, interleaved):
    """W = I / (h gamma) - J with J's meter columns zero (the split scheme's chamber block with its
    four meters last; or the meters interleaved with the states), against LAPACK's dense inverse,
    for shifts from below the entries' scale to a stiff step's. Caught: the lower block's sign,
    the meters' diagonal not inverted, a wrong un-permutation."""
    n = 8
    meter = np.array([False, True] * 4) if interleaved else np.arange(n) >= 4
    pattern = np.broadcast_to(~meter[None, :], (n, n))
    sp = Sparsity(pattern, np.arange(n))
    assert sp.quadrature == tuple(int(j) for j in np.flatnonzero(meter))
    rng = np.random.default_rng(seed)
    J = np.where(pattern, rng.normal(size=(8, n, n)) * 10.0 ** rng.uniform(-1, 1, (8, n, n)), 0.0)
    W = np.eye(n) * 10.0**log_shift - J
    got = np.asarray(_quadrature_fn(sp.quadrature)(jnp.asarray(W)))
    ref = np.linalg.inv(W)
    for g, r, w in zip(got, ref, W):
        assert np.max(np.abs(g - r)) <= 1e-12 * np.linalg.cond(w) * np.max(np.abs(r))


def test_m0_declares_its_valves_as_the_blocks():
    assert M0_SPARSITY.border == (12, 13, 14, 15)
    np.testing.assert_array_equal(M0_SPARSITY.blocks, np.arange(12).reshape(4, 3))


def test_a_border_that_leaves_no_arrow_is_refused():
    with pytest.raises(ValueError, match=r"blocks of sizes \[13\]"):
        Sparsity(M0_SPARSITY.pattern, M0_SPARSITY.color, border=(14, 15, 0))
    with pytest.raises(ValueError, match=r"border must be distinct state indices in 0..15, got \(12, 16\)"):
        Sparsity(M0_SPARSITY.pattern, M0_SPARSITY.color, border=(12, 16))
    # the border is part of the value: hash and equality see it
    assert Sparsity(M0_SPARSITY.pattern, M0_SPARSITY.color) != M0_SPARSITY


def test_arrow_solve_of_m0_matches_the_dense_inverse(models):
    """M0 `clutching` over its first 50 ms at rtol 1e-9 with the arrow inverse and with the dense
    one: the same trajectory to 1e-7 of each state's scale (the two differ by rounding only; the
    step sequences may part where a rounding tips a step's acceptance). A model without an arrow
    structure (M2) is refused with a message naming what is missing."""
    m0 = models["m0"]

    def run(linear_solver):
        cfg = epcjax.SolverConfig(solver=epcjax.Rodas5P(linear_solver=linear_solver), rtol=1e-9, atol=1e-9)
        return epcjax.simulate(m0, "clutching", t1=0.05, n_save=101, config=cfg)

    a, b = run("arrow"), run("inverse")
    scale = np.asarray(m0.state_scale)
    assert np.max(np.abs(np.asarray(a.y) - np.asarray(b.y)) / scale) < 1e-7
    assert abs(int(a.num_steps) - int(b.num_steps)) <= 0.02 * int(b.num_steps)
    cfg = epcjax.SolverConfig(solver=epcjax.Rodas5P(linear_solver="arrow"))
    with pytest.raises(ValueError, match="needs a Sparsity with a border"):
        epcjax.simulate(models["m2"], "clutching", t1=0.01, n_save=11, config=cfg)

"""The inverses of W = I / (h gamma) - J that the Rosenbrock steps form (`_rosenbrock`): small ones
in closed form, and structured ones block by block (an arrow matrix, states that feed no rate).

Why explicit inverses: the stage solves are then one matvec each, and on the CPU under vmap
LAPACK's batched inverse runs one small factorisation per lane, while the closed forms here are
elementwise arithmetic over the lanes.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np


def _inverse4(M):
    """Inverses of a stack ``(..., 4, 4)`` in closed form: the adjugate from the 2x2 minors of the
    top two rows (s) and the bottom two (c) (Laplace expansion), over det = sum of their products."""
    a = [[M[..., i, j] for j in range(4)] for i in range(4)]
    s = [a[0][0] * a[1][1] - a[1][0] * a[0][1], a[0][0] * a[1][2] - a[1][0] * a[0][2],
         a[0][0] * a[1][3] - a[1][0] * a[0][3], a[0][1] * a[1][2] - a[1][1] * a[0][2],
         a[0][1] * a[1][3] - a[1][1] * a[0][3], a[0][2] * a[1][3] - a[1][2] * a[0][3]]  # fmt: skip
    c = [a[2][0] * a[3][1] - a[3][0] * a[2][1], a[2][0] * a[3][2] - a[3][0] * a[2][2],
         a[2][0] * a[3][3] - a[3][0] * a[2][3], a[2][1] * a[3][2] - a[3][1] * a[2][2],
         a[2][1] * a[3][3] - a[3][1] * a[2][3], a[2][2] * a[3][3] - a[3][2] * a[2][3]]  # fmt: skip
    det = s[0] * c[5] - s[1] * c[4] + s[2] * c[3] + s[3] * c[2] - s[4] * c[1] + s[5] * c[0]
    adj = [
        [a[1][1] * c[5] - a[1][2] * c[4] + a[1][3] * c[3], -a[0][1] * c[5] + a[0][2] * c[4] - a[0][3] * c[3],
         a[3][1] * s[5] - a[3][2] * s[4] + a[3][3] * s[3], -a[2][1] * s[5] + a[2][2] * s[4] - a[2][3] * s[3]],
        [-a[1][0] * c[5] + a[1][2] * c[2] - a[1][3] * c[1], a[0][0] * c[5] - a[0][2] * c[2] + a[0][3] * c[1],
         -a[3][0] * s[5] + a[3][2] * s[2] - a[3][3] * s[1], a[2][0] * s[5] - a[2][2] * s[2] + a[2][3] * s[1]],
        [a[1][0] * c[4] - a[1][1] * c[2] + a[1][3] * c[0], -a[0][0] * c[4] + a[0][1] * c[2] - a[0][3] * c[0],
         a[3][0] * s[4] - a[3][1] * s[2] + a[3][3] * s[0], -a[2][0] * s[4] + a[2][1] * s[2] - a[2][3] * s[0]],
        [-a[1][0] * c[3] + a[1][1] * c[1] - a[1][2] * c[0], a[0][0] * c[3] - a[0][1] * c[1] + a[0][2] * c[0],
         -a[3][0] * s[3] + a[3][1] * s[1] - a[3][2] * s[0], a[2][0] * s[3] - a[2][1] * s[1] + a[2][2] * s[0]],
    ]  # fmt: skip
    return jnp.stack([jnp.stack(row, -1) for row in adj], -2) / det[..., None, None]


SMALL_MAX_N = 4  # up to this size `small_inverse` inverts in closed form
INV_MAX_N = 24  # up to this size the stage solves use W^-1 (a matvec each), above an LU


def small_inverse(M):
    """Inverses of a stack ``(..., b, b)`` of b <= `SMALL_MAX_N` matrices in closed form (adjugate
    over the determinant): elementwise arithmetic that vectorises over lanes, where LAPACK's
    batched inverse runs one small factorisation per matrix (M0's chamber block at 64 lanes:
    LAPACK's 4x4 0.6 us more per lane than the closed form)."""
    b = M.shape[-1]
    if b == 4:
        return _inverse4(M)
    if b == 1:
        return 1.0 / M
    if b == 2:
        a, c, d, e = M[..., 0, 0], M[..., 0, 1], M[..., 1, 0], M[..., 1, 1]
        adj = jnp.stack([jnp.stack([e, -c], -1), jnp.stack([-d, a], -1)], -2)
        return adj / (a * e - c * d)[..., None, None]
    (a, c, d), (e, f, g), (k, m, q) = ((M[..., i, 0], M[..., i, 1], M[..., i, 2]) for i in range(3))
    c00, c01, c02 = f * q - g * m, -(e * q - g * k), e * m - f * k  # cofactors of the first row
    det = a * c00 + c * c01 + d * c02
    adj = jnp.stack([jnp.stack([c00, -(c * q - d * m), c * g - d * f], -1),
                     jnp.stack([c01, a * q - d * k, -(a * g - d * e)], -1),
                     jnp.stack([c02, -(a * m - c * k), a * f - c * e], -1)], -2)  # fmt: skip
    return adj / det[..., None, None]


def arrow_inverse(W, blocks: np.ndarray, border: np.ndarray):
    """W^-1 of an arrow matrix: ``blocks`` (k, b) index groups with no coupling between groups,
    coupled only through the ``border`` states, by the Schur complement on the border:

        S = E - sum_k C_k D_k^-1 B_k,   W^-1 = [[D^-1 + Y S^-1 C D^-1, -Y S^-1], [-S^-1 C D^-1, S^-1]]

    with D_k the diagonal blocks, B_k / C_k their border columns / rows, E the border block and
    Y_k = D_k^-1 B_k. The blocks are inverted in closed form (`small_inverse`), S too up to
    `SMALL_MAX_N` border states (M0's four), else by LAPACK (with pivoting). Why by hand: no
    library forms a structured inverse inside a jitted, vmapped step, and LAPACK's batched inverse
    runs one small factorisation per lane (M0 at 256 lanes: ``jnp.linalg.inv``'s 16x16 6.5 us per
    lane, this one 3.3 us, each timed alone; bench/batch_m0.py, docs/performance.md).
    The result is the full (n, n) inverse, so the stage solves stay one matvec each."""
    n = W.shape[-1]
    k, b = blocks.shape
    D = W[blocks[:, :, None], blocks[:, None, :]]  # (k, b, b)
    B = W[blocks[:, :, None], border[None, None, :]]  # (k, b, m)
    C = W[border[None, :, None], blocks[:, None, :]]  # (k, m, b)
    E = W[border[:, None], border[None, :]]  # (m, m)
    Di = small_inverse(D)
    Y = Di @ B  # (k, b, m)
    S = E - jnp.einsum("kij,kjl->il", C, Y)
    Si = small_inverse(S) if S.shape[-1] <= SMALL_MAX_N else jnp.linalg.inv(S)
    CD = C @ Di  # (k, m, b): C_k D_k^-1
    YS = Y @ Si  # (k, b, m)
    inner = blocks.reshape(-1)
    out = jnp.zeros((n, n), W.dtype)
    # block rows i, block columns l of the inner part: delta_il D_i^-1 + YS_i CD_l
    TL = jnp.einsum("iam,lmc->ialc", YS, CD).reshape(k * b, k * b)
    TL = TL + (jnp.eye(k, dtype=W.dtype)[:, None, :, None] * Di[:, :, None, :]).reshape(k * b, k * b)
    out = out.at[inner[:, None], inner[None, :]].set(TL)
    out = out.at[inner[:, None], border[None, :]].set(-YS.reshape(k * b, -1))
    out = out.at[border[:, None], inner[None, :]].set(-jnp.einsum("am,lmc->alc", Si, CD).reshape(-1, k * b))
    return out.at[border[:, None], border[None, :]].set(Si)


def with_inverse_derivative(inverse: Callable):
    """``inverse`` (a function ``W -> W^-1``) differentiated as an inverse, d(W^-1) = -W^-1 dW W^-1
    (two matmuls), instead of through its closed-form arithmetic. Why: the adjugates' derivative
    is a large program: with it, the first reverse gradient of an M0 solve compiled ~1.4x longer
    than with LAPACK's inverse (whose derivative JAX forms this way too)."""

    @jax.custom_jvp
    def inv(W):
        return inverse(W)

    @inv.defjvp
    def _jvp(primals, tangents):
        (W,), (dW,) = primals, tangents
        Wi = inv(W)
        return Wi, -(Wi @ dW @ Wi)

    return inv


def auto_inverse(W, sparsity=None):
    """W^-1 in the cheapest exact form that the size and the `Sparsity` allow (``linear_solver=
    "auto"``), differentiated as an inverse (`with_inverse_derivative`), or ``None`` above
    `INV_MAX_N` states without a structure (an LU then): in closed form up to `SMALL_MAX_N` states
    (M1, M2, the split scheme's valve blocks); by blocks where states feed no rate
    (`quadrature_inverse`: the split scheme's chamber block with its meters, the metered M0), with
    the rest inverted in the same way; block by block where the sparsity declares an arrow
    (`arrow_inverse`: M0, 1.5x a batch and a single solve against LAPACK's 16x16); else LAPACK's."""
    form = _auto_form(W.shape[-1], sparsity)
    return None if form is None else with_inverse_derivative(form)(W)


def _auto_form(n: int, sparsity) -> Callable | None:
    """`auto_inverse`'s choice for an n x n W with this sparsity: a function W -> W^-1, or None."""
    if n <= SMALL_MAX_N:
        return small_inverse
    if sparsity is not None and sparsity.quadrature:
        quadrature = sparsity.quadrature
        inner = _auto_form(n - len(quadrature), sparsity.without(quadrature))
        return lambda W: quadrature_inverse(W, quadrature, inner=inner)
    if sparsity is not None and sparsity.border is not None:
        return arrow_form(sparsity)
    return jnp.linalg.inv if n <= INV_MAX_N else None


def arrow_form(sparsity) -> Callable:
    """``W -> W^-1`` by `arrow_inverse` with the blocks and border that ``sparsity`` declares."""
    blocks, border = sparsity.blocks, np.asarray(sparsity.border)
    return lambda W: arrow_inverse(W, blocks, border)


def quadrature_inverse(W, quadrature: tuple, inner=None):
    """W^-1 where the ``quadrature`` states (sorted indices) feed no rate (their columns of J are
    zero, as the split scheme's mass meters): with R the other states,

        W = [[W_RR, 0], [W_QR, D]],   W^-1 = [[W_RR^-1, 0], [-D^-1 W_QR W_RR^-1, D^-1]],

    D = W_QQ diagonal (I / (h gamma)). W_RR is inverted by ``inner(W_RR)`` if given (`auto_inverse`
    passes its choice for the rest), else in closed form up to `SMALL_MAX_N` states
    (`small_inverse`), else by LAPACK. Why by hand: no library inverts this structure inside a
    jitted, vmapped step; on M0's chamber block with its four meters (8 states) it replaces
    LAPACK's 8x8 inverse by a closed-form 4x4 (docs/performance.md)."""
    n = W.shape[-1]
    quad = np.asarray(quadrature)
    rest = np.setdiff1d(np.arange(n), quad)
    A = W[rest[:, None], rest[None, :]]
    inner = inner or (small_inverse if rest.size <= SMALL_MAX_N else jnp.linalg.inv)
    Ai = inner(A)
    dq = 1.0 / W[quad, quad]
    lower = -dq[:, None] * (W[quad[:, None], rest[None, :]] @ Ai)
    # in the order (R, Q), then back to the states' order (static index arrays)
    block = jnp.concatenate([jnp.concatenate([Ai, jnp.zeros((rest.size, quad.size), W.dtype)], axis=1),
                             jnp.concatenate([lower, jnp.diag(dq)], axis=1)], axis=0)  # fmt: skip
    order = np.argsort(np.concatenate([rest, quad]))
    if np.array_equal(order, np.arange(n)):
        return block
    return block[order[:, None], order[None, :]]

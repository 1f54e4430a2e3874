"""A stiffly accurate Rosenbrock integrator in a single while loop: `epcjax.solve`'s fast path.

Why not diffrax's implicit Runge-Kutta (Kvaerno5 + Newton) for the plants: on this CPU the cost
is per step, not the number of steps (M0 clutching: ~3500 steps either way), and a Kvaerno step
solves six nonlinear stage equations, each Newton iteration re-linearising (a jacfwd and an LU
per iteration: ~20 Jacobians per step), inside diffrax's general-purpose loop (~30 us of
bookkeeping per step even for a trivial ODE). A Rosenbrock method is linearly implicit: **one
Jacobian and one factorisation per step**, then one linear solve per stage, no iteration and
no convergence test. Rodas5P (Steinebach 2023; order 5, embedded order 4, stiffly accurate,
L-stable, dense output of order 4) gives about the same step counts as Kvaerno5 here.

Why hand-written: diffrax (0.7.2, the version pinned here) has no Rosenbrock (linearly implicit)
solver at all: its stiff solvers are the implicit Runge-Kutta families (ImplicitEuler, Kvaerno3-5,
KenCarp3-5, SIL3), all of which go through a root finder, and none of the project's dependencies
(optimistix, lineax, equinox) provides one; so the tableau, the step and the controller are
written out below (about 200 lines), checked against closed-form solutions, finite-difference
sensitivities and CVODES (tests/test_fastpath.py, tests/bench/test_peers.py). Measured on M0
clutching at rtol 1e-6: Rodas5P 0.32 s against Kvaerno5 + Newton 1.5 s, and more accurate
(bench/results/work_precision.md).

The step (Hairer-Wanner's transformed form, as in OrdinaryDiffEq.jl):

    W = I / (h gamma) - J,     J = df/dz (finite differences, one vmapped evaluation)
    W k_i = f(t + c_i h, z + sum_j a_ij k_j) + sum_j (C_ij / h) k_j + d_i h df/dt
    z_new = z + sum_j a_sj k_j + k_s,   error estimate k_s.

Step control: the PID controller of diffrax (``pcoeff``, ``icoeff``; the I controller by
default), with the factor limited to ``[FACMIN, FACMAX]`` and no growth on the step after a
rejection (Hairer's rule; removes the reject/accept ping-pong at the valve impacts). Steps land
exactly on the input's switching instants, and every stage of a step sees the input of that
step (`epcjax.solvers._prepare.hold`). The outputs on ``ts`` come from the dense output.

A second family for derivatives: the W-method ROS34PW2 (order 3, `_ros34pw2`), whose order
holds for any matrix in W; its Jacobian is therefore held constant for AD (`Tableau.w_method`),
which makes S(t) and gradients exact for the discretisation without second derivatives of f
(docs/performance.md, "Derivatives: a W-method").

The loop is an `equinox.internal.while_loop`: ``kind="lax"`` for forward-mode AD (jvp/jacfwd,
the "forward" adjoint) and ``kind="checkpointed"`` for reverse mode (the "recursive" adjoint,
like diffrax's `RecursiveCheckpointAdjoint`); both vmap.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import diffrax
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np

SUCCESS = diffrax.RESULTS.successful._value
MAX_STEPS = diffrax.RESULTS.max_steps_reached._value
DT_MIN = diffrax.RESULTS.dt_min_reached._value
NONFINITE = diffrax.RESULTS.nonfinite._value

SAFETY = 0.9
FACMIN = 0.2
FACMAX = 6.0
SAVE_WINDOW = 8  # at most this many output times per step (steps are capped to it): no inner loop
INV_MAX_N = 24  # up to this size the stage solves use W^-1 (a matvec each), above an LU
H_BITS = 9  # significant bits of the step size (`_quantise`)
_EXPERIMENT = {"linsolve": "auto"}  # switch for the per-step benchmarks


class Tableau(NamedTuple):
    """A Rosenbrock method in the transformed form (A, C, gamma, c, d), dense-output rows H."""

    name: str
    A: np.ndarray  # (s, s) stage arguments z + A[i] @ K; its last row gives z_new - k_s
    C: np.ndarray  # (s, s) stage couplings, divided by h
    gamma: float
    c: np.ndarray  # (s,) stage times
    d: np.ndarray  # (s,) df/dt coefficients
    H: np.ndarray  # (m, s) dense output: y(th) = (1-th) z + th (z_new + (1-th)(D0 + th (D1 + th D2)))
    error_order: float  # order of the embedded solution
    # Solution and error weights on the transformed stages, z_new = z + M @ K, err = E @ K; None:
    # the Rodas convention (stiffly accurate with the embedded solution as the last stage's
    # argument: z_new = z + A[-1] @ K + k_s, err = k_s).
    M: np.ndarray | None = None
    E: np.ndarray | None = None
    # A W-method keeps its order with any matrix in place of df/dz; its Jacobian is then held
    # constant for AD (`integrate`), which is exact for the discretisation and cheap.
    w_method: bool = False


def _rodas5p() -> Tableau:
    """Rodas5P, G. Steinebach (2023); coefficients as in OrdinaryDiffEq.jl's tableau."""
    s = 8
    A = np.zeros((s, s))
    C = np.zeros((s, s))
    A[1, :1] = [3.0]
    A[2, :2] = [2.849394379747939, 0.45842242204463923]
    A[3, :3] = [-6.954028509809101, 2.489845061869568, -10.358996098473584]
    A[4, :4] = [2.8029986275628964, 0.5072464736228206, -0.3988312541770524, -0.04721187230404641]
    A[5, :5] = [-7.502846399306121, 2.561846144803919, -11.627539656261098, -0.18268767659942256,
                0.030198172008377946]  # fmt: skip
    A[6, :6] = list(A[5, :5]) + [1.0]
    A[7, :7] = list(A[5, :5]) + [1.0, 1.0]
    C[1, :1] = [-14.155112264123755]
    C[2, :2] = [-17.97296035885952, -2.859693295451294]
    C[3, :3] = [147.12150275711716, -1.41221402718213, 71.68940251302358]
    C[4, :4] = [165.43517024871676, -0.4592823456491126, 42.90938336958603, -5.961986721573306]
    C[5, :5] = [24.854864614690072, -3.0009227002832186, 47.4931110020768, 5.5814197821558125,
                -0.6610691825249471]  # fmt: skip
    C[6, :6] = [30.91273214028599, -3.1208243349937974, 77.79954646070892, 34.28646028294783,
                -19.097331116725623, -28.087943162872662]  # fmt: skip
    C[7, :7] = [37.80277123390563, -3.2571969029072276, 112.26918849496327, 66.9347231244047,
                -40.06618937091002, -54.66780262877968, -9.48861652309627]  # fmt: skip
    c = np.array([0.0, 0.6358126895828704, 0.4095798393397535, 0.9769306725060716, 0.4288403609558664, 1.0, 1.0, 1.0])
    d = np.array([0.21193756319429014, -0.42387512638858027, -0.3384627126235924, 1.8046452872882734,
                  2.325825639765069, 0.0, 0.0, 0.0])  # fmt: skip
    H = np.array([
        [25.948786856663858, -2.5579724845846235, 10.433815404888879, -2.3679251022685204, 0.524948541321073,
         1.1241088310450404, 0.4272876194431874, -0.17202221070155493],
        [-9.91568850695171, -0.9689944594115154, 3.0438037242978453, -24.495224566215796, 20.176138334709044,
         15.98066361424651, -6.789040303419874, -6.710236069923372],
        [11.419903575922262, 2.8879645146136994, 72.92137995996029, 80.12511834622643, -52.072871366152654,
         -59.78993625266729, -0.15582684282751913, 4.883087185713722],
    ])  # fmt: skip
    return Tableau("rodas5p", A, C, 0.21193756319429014, c, d, H, 4.0)


def _rodas4() -> Tableau:
    """Rodas4, Hairer & Wanner (1996), order 4(3), dense output of order 3."""
    A = np.array([
        [0, 0, 0, 0, 0, 0], [1.544, 0, 0, 0, 0, 0], [0.9466785280815826, 0.2557011698983284, 0, 0, 0, 0],
        [3.314825187068521, 2.896124015972201, 0.9986419139977817, 0, 0, 0],
        [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950, 0, 0],
        [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950, 1, 0]])  # fmt: skip
    C = np.zeros((6, 6))
    C[:, :5] = [
        [0, 0, 0, 0, 0], [-5.6688, 0, 0, 0, 0], [-2.430093356833875, -0.2063599157091915, 0, 0, 0],
        [-0.1073529058151375, -9.594562251023355, -20.47028614809616, 0, 0],
        [7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160, 0],
        [8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136, -6.058818238834054]]  # fmt: skip
    c = np.array([0, 0.386, 0.21, 0.63, 1, 1])
    d = np.array([0.25, -0.1043, 0.1035, -0.0362, 0, 0])
    H = np.array([
        [10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823, 1.025137723295662, 0],
        [-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386, -6.594389125716872, 0]])  # fmt: skip
    return Tableau("rodas4", A.astype(float), C, 0.25, c.astype(float), d.astype(float), H, 3.0)


def _from_gamma_form(name, alpha, Gamma, b, b_hat, b_interp, error_order, w_method) -> Tableau:
    """A method given in the original (alpha, Gamma, b, b_hat) form (Hairer-Wanner IV.7 (7.4))
    in the transformed form used here (HW IV (7.25)): with u_i = sum_j Gamma_ij k_j,
    A = alpha Gamma^-1, C = diag(1/gamma) - Gamma^-1, M = b Gamma^-1, E = (b - b_hat) Gamma^-1,
    c = row sums of alpha, d = row sums of Gamma. ``b_interp`` (s, 3): a cubic interpolant
    y(th) = z + sum_i (sum_k b_interp[i, k] th^(k+1)) k_i, rewritten into the rows H of the
    dense-output form of `Tableau` (D0 = -(P1 + P2), D1 = -P2, D2 = 0 for y = z + th P0 +
    th^2 P1 + th^3 P2)."""
    alpha, Gamma = np.asarray(alpha, float), np.asarray(Gamma, float)
    Gi = np.linalg.inv(Gamma)
    gamma = float(Gamma[0, 0])
    P = np.asarray(b_interp, float).T @ Gi  # (3, s): P_k as weights on the transformed stages
    H = np.stack([-(P[1] + P[2]), -P[2], np.zeros_like(P[2])])
    return Tableau(name, alpha @ Gi, np.diag(1.0 / np.diag(Gamma)) - Gi, gamma, alpha.sum(axis=1), Gamma.sum(axis=1),
                   H, error_order, np.asarray(b, float) @ Gi, (np.asarray(b, float) - np.asarray(b_hat, float)) @ Gi,
                   w_method)  # fmt: skip


def _ros34pw2() -> Tableau:
    """ROS34PW2, J. Rang and L. Angermann (2005, BIT 45): a Rosenbrock-W method of order 3
    (embedded 2), 4 stages, stiffly accurate and L-stable; cubic dense output as registered for
    it in PETSc's TSROSW ("ra34pw2")."""
    g = 4.3586652150845900e-01
    alpha = [[0, 0, 0, 0], [8.7173304301691801e-01, 0, 0, 0],
             [8.4457060015369423e-01, -1.1299064236484185e-01, 0, 0], [0, 0, 1, 0]]  # fmt: skip
    Gamma = [[g, 0, 0, 0], [-8.7173304301691801e-01, g, 0, 0],
             [-9.0338057013044082e-01, 5.4180672388095326e-02, g, 0],
             [2.4212380706095346e-01, -1.2232505839045147e+00, 5.4526025533510214e-01, g]]  # fmt: skip
    b = [2.4212380706095346e-01, -1.2232505839045147e+00, 1.5452602553351020e+00, g]
    b_hat = [3.7810903145819369e-01, -9.6042292212423178e-02, 0.5, 2.1793326075422950e-01]
    b_interp = [[1.0564298455794094, -1.3864882699759573, 0.5721822314575016],
                [2.296429974281067, -8.262611700275677, 4.742931142090097],
                [-1.307599564525376, 7.250979895056055, -4.398120075195578],
                [-1.045260255335102, 2.398120075195581, -0.9169932983520199]]  # fmt: skip
    return _from_gamma_form("ros34pw2", alpha, Gamma, b, b_hat, b_interp, 2.0, True)


TABLEAUS = {"rodas5p": _rodas5p(), "rodas4": _rodas4(), "ros34pw2": _ros34pw2()}


class Result(NamedTuple):
    ys: jax.Array  # (n_t, n) on ts (inf where not reached)
    z_final: jax.Array
    t_final: jax.Array
    num_steps: jax.Array
    num_accepted: jax.Array
    num_rejected: jax.Array
    result: jax.Array  # diffrax.RESULTS code


class _State(NamedTuple):
    t: jax.Array
    z: jax.Array
    h: jax.Array
    prev_inv_err: jax.Array
    prev_rejected: jax.Array
    save_index: jax.Array
    ys: jax.Array
    num_steps: jax.Array
    num_accepted: jax.Array
    num_rejected: jax.Array
    result: jax.Array


class Sparsity(NamedTuple):
    """A known sparsity pattern of df/dz and a column colouring of it: columns of one colour
    touch disjoint rows, so one perturbed evaluation gives all their columns (Curtis-Powell-Reid)."""

    pattern: np.ndarray  # (n, n) bool, pattern[r, j]: row r depends on z_j
    color: np.ndarray  # (n,) int, colour of each column

    @property
    def n_colors(self) -> int:
        return int(self.color.max()) + 1


def _fd_jacobian(f, t, z, sparsity: Sparsity | None = None):
    """(f(t, z), df/dz) by forward differences in one vmapped evaluation of 1 + n states (or
    1 + n_colors with a `Sparsity`)."""
    n = z.shape[0]
    delta = jax.lax.stop_gradient(1.4901161193847656e-08 * jnp.maximum(jnp.abs(z), 1.0))
    delta = jax.lax.stop_gradient((z + delta) - z)  # exactly representable increments
    if sparsity is None:
        Z = jnp.concatenate([z[None], z[None] + jnp.diag(delta)], axis=0)
        F = jax.vmap(lambda zz: f(t, zz))(Z)
        return F[0], ((F[1:] - F[0]) / delta[:, None]).T
    onehot = jnp.asarray(np.arange(sparsity.n_colors)[:, None] == sparsity.color[None, :], z.dtype)
    Z = jnp.concatenate([z[None], z[None] + onehot * delta[None, :]], axis=0)
    F = jax.vmap(lambda zz: f(t, zz))(Z)
    dF = F[1:] - F[0]  # (colours, rows)
    J = dF[sparsity.color].T / delta[None, :]  # entry (r, j) from the colour of column j
    return F[0], jnp.where(jnp.asarray(sparsity.pattern), J, 0.0)


def _quantise(h):
    """``h`` rounded down to ``H_BITS`` significant bits (exact: frexp, a power-of-two scaling,
    floor, ldexp).

    Why: reverse mode replays steps from checkpoints (`eqxi.while_loop(kind="checkpointed")`),
    and XLA compiles the replay differently from the forward pass, so its values differ in the
    last bit. The step-size controller feeds those differences back into h, and M0's step
    sequence (valve impacts) amplifies them: measured on M0 clutching, the replayed steps drifted
    from the forward ones (t off by 5e-7 s after 4500 steps, 759 replayed accept decisions
    flipped) and the reverse gradient was wrong by 0.6-23 % (mu_pst) against forward mode. With
    h on a grid of relative spacing at most 2^(1 - H_BITS) a last-bit difference in the error estimate
    moves h only if it lies within that bit of a grid point, so the replay takes exactly the
    forward pass's steps (checked by tests/test_fastpath.py::test_reverse_replays_the_steps).
    The controller loses less than 2^(1 - H_BITS) (0.4 %) of each step."""
    m, e = jnp.frexp(h)
    return jnp.ldexp(jnp.floor(m * float(2**H_BITS)) / float(2**H_BITS), e)


def _combine(coefs: np.ndarray, Ks: list, like):
    """sum_j coefs[j] Ks[j] with the coefficients as constants (zeros skipped)."""
    acc = None
    for cf, k in zip(coefs, Ks):
        if cf != 0.0:
            term = float(cf) * k
            acc = term if acc is None else acc + term
    return jnp.zeros_like(like) if acc is None else acc


def integrate(
    step_rhs: Callable,
    z0,
    t0,
    t1,
    ts,
    jumps,
    *,
    rtol,
    atol,
    dt0,
    pcoeff,
    icoeff,
    max_steps: int,
    kind: str = "lax",
    tableau: Tableau = TABLEAUS["rodas5p"],
    autonomous: bool = False,
    fixed_steps: int = 0,
    sparsity: Sparsity | None = None,
    checkpoints: int | None = None,
) -> Result:
    """Integrate dz/dt = f(t, z) from ``t0`` to ``t1``, saving on ``ts`` (non-decreasing, inside
    [t0, t1]).

    Args:
        step_rhs: ``step_rhs(t_start, t_stop) -> f(t, z)``: the vector field for one step that
            starts at ``t_start``; stage times are clamped to ``[t_start, t_stop]``, where
            ``t_stop`` lies before the next switching instant.
        jumps: switching instants (sorted, may lie outside [t0, t1]) or ``None``.
        rtol, atol: mixed error test on the RMS norm of ``err / (atol + rtol max(|z|, |z_new|))``.
        max_steps: step budget (accepted + rejected), as diffrax's.
        kind: ``"lax"`` (forward-mode AD) or ``"checkpointed"`` (reverse-mode AD).
        autonomous: f does not depend on t within a step (skip df/dt).
        sparsity: a `Sparsity` of df/dz (fewer evaluations for the Jacobian), or ``None``.
        checkpoints: ``kind="checkpointed"`` only: step states kept for the backward pass;
            ``None``: all ``max_steps`` (nothing is recomputed; memory ``max_steps`` carries,
            allocated only under reverse-mode AD), else at most this many (the backward pass
            recomputes steps from them; `_quantise` keeps the replay on the forward steps).
        fixed_steps: ``N > 0``: exactly N equal steps, no error control and no landing on
            switching instants (each step holds the input of its start); for short intervals
            with a constant input (the 5 ms control steps of a sampled-data loop).
    """
    tab = tableau
    s = tab.A.shape[0]
    dtype = jnp.result_type(z0, float)
    z0 = jnp.asarray(z0, dtype)
    n = z0.shape[0]
    t0 = jnp.asarray(t0, dtype)
    t1 = jnp.asarray(t1, dtype)
    ts = jnp.asarray(ts, dtype)
    nts = ts.shape[0]
    jumps = jnp.full((1,), jnp.inf, dtype) if jumps is None or jumps.shape[-1] == 0 else jnp.asarray(jumps, dtype)
    H = np.zeros((3, s))
    H[: tab.H.shape[0]] = tab.H
    eye = jnp.eye(n, dtype=dtype)
    k_err = tab.error_order + 1.0
    beta1 = (pcoeff + icoeff) / k_err
    beta2 = -pcoeff / k_err

    fixed = fixed_steps > 0
    h_fixed = (t1 - t0) / max(fixed_steps, 1)

    def body(st: _State) -> _State:
        t, z = st.t, st.z
        if fixed:
            t_new = jnp.where(st.num_steps + 1 >= fixed_steps, t1, t0 + (st.num_steps + 1) * h_fixed)
            h = t_new - t
            t_stop = t_new
        else:
            nxt = jnp.min(jnp.where(jumps > t, jumps, jnp.inf))
            # no step covers more than SAVE_WINDOW output times
            cap = jnp.where(st.save_index + SAVE_WINDOW - 1 < nts, ts[jnp.minimum(st.save_index + SAVE_WINDOW - 1, nts - 1)], jnp.inf)
            cap = jnp.where(cap > t, cap, jnp.inf)
            t_end = jnp.minimum(t1, nxt)
            lands = st.h >= t_end - t
            t_new = jnp.where(lands, t_end, t + st.h)
            capped = (t_new > cap) & ~(lands & (nxt <= t1) & (t_end <= cap))
            t_new = jnp.where(capped, cap, t_new)
            lands = lands & ~capped
            # A lane that is done (t1 reached, failed or out of steps) still runs the body under
            # vmap (its result is discarded by the batched while loop's select), with t_new = t:
            # h = 0 would make W, the stage couplings C/h and the dense output infinite, and in
            # reverse mode the select's zero cotangent times those infinities is NaN, poisoning
            # the gradient of every lane that shares a parameter (found 2026-12-18: a vmapped
            # jax.grad of two M0 solves whose lanes finished at different iterations was NaN).
            # A done lane takes a small trial step instead (at most dt0: its stages stay near z),
            # discarded like before; a live lane's step is unchanged.
            live = (t < t1) & (st.result == SUCCESS) & (st.num_steps < max_steps)
            h = jnp.where(live, t_new - t, jnp.minimum(st.h, dt0))
            t_stop = jnp.where(lands & (nxt <= t1), jnp.nextafter(t_end, -jnp.inf), t_new)
            t_stop = jnp.maximum(t_stop, t)
        f = step_rhs(t, t_stop)
        # (reusing f0 and J after a rejection, same t and z, was tried: no gain, the lax.cond
        # costs what the skipped evaluations save)
        f0, J = _fd_jacobian(f, t, z, sparsity)
        if autonomous:
            ft = jnp.zeros_like(f0)
        else:
            tt = jnp.minimum(t + jnp.sqrt(jnp.finfo(dtype).eps) * jnp.maximum(jnp.abs(t), h), t_stop)
            dtt = tt - t
            ft = jnp.where(dtt > 0, (f(tt, z) - f0) / jnp.where(dtt > 0, dtt, 1.0), 0.0)
        if tab.w_method:
            # A W-method is of its order for any matrix in W (HW IV.7, "W-methods"): holding J
            # and df/dt constant for AD makes the tangent (cotangent) of a step the same W-method
            # applied to the sensitivity equation dS/dt = J S + df/dlambda, with J at the step's
            # start in W; the derivatives are then as accurate as the states and skip the
            # second derivatives of f (the derivative of the FD Jacobian). f0, the first stage's
            # right-hand side, is evaluated once more on its own, so that no tangent of the
            # batched FD evaluation is used and XLA drops them all.
            J = jax.lax.stop_gradient(J)
            ft = jax.lax.stop_gradient(ft)
            f0 = f(t, z)
        W = eye / (h * tab.gamma) - J
        linsolve = _EXPERIMENT["linsolve"]
        if linsolve == "inv" or (linsolve == "auto" and n <= INV_MAX_N):
            Wi = jnp.linalg.inv(W)

            def solve(r):
                return Wi @ r
        else:
            lu = jax.scipy.linalg.lu_factor(W)

            def solve(r):
                return jax.scipy.linalg.lu_solve(lu, r)

        # The stages are unrolled with the tableau's coefficients as Python constants: the stage
        # sums z + sum_j a_ij k_j and sum_j (C_ij / h) k_j then fuse with the vector field into
        # one XLA kernel per stage. On the CPU the cost of a step is the number of kernels it
        # launches, not arithmetic: against a fori_loop over the stages (dynamic tableau rows,
        # a K.at[i].set per stage) this took M0 from ~40 to ~18-25 us per step (timed in a jitted
        # loop; docs/performance.md, "Making it fast").
        Ks = [solve(f0 + (float(tab.d[0]) * h) * ft)]
        for i in range(1, s):
            ti = jnp.clip(t + float(tab.c[i]) * h, t, t_stop)
            r = f(ti, z + _combine(tab.A[i, :i], Ks, z)) + _combine(tab.C[i, :i], Ks, z) / h
            if not autonomous and tab.d[i] != 0.0:
                r = r + (float(tab.d[i]) * h) * ft
            Ks.append(solve(r))
        if tab.M is None:
            err = Ks[s - 1]
            z_new = z + _combine(tab.A[s - 1], Ks, z) + err
        else:
            err = _combine(tab.E, Ks, z)
            z_new = z + _combine(tab.M, Ks, z)
        D = [_combine(H[m], Ks, z) for m in range(3)]  # dense-output polynomial coefficients
        # the step-size control is not differentiated (as in diffrax): derivatives are those of
        # the discretisation with its step sizes held fixed
        sc = atol + rtol * jnp.maximum(jnp.abs(z), jnp.abs(z_new))
        en = jax.lax.stop_gradient(jnp.sqrt(jnp.mean((err / sc) ** 2)))
        finite = jnp.isfinite(en) & jnp.all(jnp.isfinite(jax.lax.stop_gradient(z_new)))
        accept = finite & ((en <= 1.0) | fixed) & (st.result == SUCCESS)

        ys = st.ys
        if not fixed:
            # one scatter of the (up to SAVE_WINDOW) valid rows; the others go to a spare last row
            # that is dropped at the end, so that every output row is written once (the
            # checkpointed loop's reverse pass needs that; an out-of-bounds "drop" does not work
            # there: equinox reads the cotangent back with a clamped index). Measured 85 -> 41 us
            # per M0 step against eight predicated single-row writes, whose selects copied the
            # whole buffer on every write.
            ks = st.save_index + jnp.arange(SAVE_WINDOW, dtype=st.save_index.dtype)
            kk = jnp.minimum(ks, nts - 1)
            valid = accept & (ks < nts) & (ts[kk] <= t_new)
            th = jnp.clip((ts[kk] - t) / h, 0.0, 1.0)[:, None]
            th1 = 1.0 - th
            vals = th1 * z + th * (z_new + th1 * (D[0] + th * (D[1] + th * D[2])))
            ys = ys.at[jnp.where(valid, ks, nts)].set(vals)
            n_saved = jnp.sum(valid, dtype=st.save_index.dtype)
        if fixed:  # fixed steps are not capped: save with a loop
            def save_cond(ss):
                k, _ = ss
                return accept & (k < nts) & (ts[jnp.minimum(k, nts - 1)] <= t_new)

            def save_body(ss):
                k, ys = ss
                th = jnp.clip((ts[k] - t) / h, 0.0, 1.0)
                th1 = 1.0 - th
                val = th1 * z + th * (z_new + th1 * (D[0] + th * (D[1] + th * D[2])))
                return k + 1, ys.at[k].set(val)

            save_index, ys = eqxi.while_loop(save_cond, save_body, (st.save_index, ys), max_steps=nts,
                                             buffers=lambda ss: ss[1], kind=kind, checkpoints=nts)  # fmt: skip
        else:
            save_index = st.save_index + n_saved

        # step-size control
        inv_err = 1.0 / jnp.maximum(jnp.where(finite, en, jnp.inf), 1e-10)
        fac_ok = SAFETY * inv_err**beta1 * st.prev_inv_err**beta2
        fac_ok = jnp.clip(fac_ok, FACMIN, jnp.where(st.prev_rejected, 1.0, FACMAX))
        fac_rej = jnp.clip(SAFETY * inv_err ** (1.0 / k_err), FACMIN, SAFETY)
        fac = jnp.where(accept, fac_ok, jnp.where(finite, fac_rej, 0.25))
        h_next = _quantise(jax.lax.stop_gradient(h * fac))
        tiny = h_next < 16.0 * jnp.finfo(dtype).eps * jnp.maximum(jnp.abs(t), 1.0)
        if fixed:
            h_next = h_fixed
            result = jnp.where(finite, st.result, NONFINITE)
        else:
            result = jnp.where(~accept & tiny, DT_MIN, st.result)
        return _State(
            t=jnp.where(accept, t_new, t),
            z=jnp.where(accept, z_new, z),
            h=h_next,
            prev_inv_err=jnp.where(accept, inv_err, st.prev_inv_err),
            prev_rejected=~accept,
            save_index=save_index,
            ys=ys,
            num_steps=st.num_steps + 1,
            num_accepted=st.num_accepted + accept.astype(st.num_accepted.dtype),
            num_rejected=st.num_rejected + (~accept).astype(st.num_rejected.dtype),
            result=result,
        )

    if fixed:
        max_steps = fixed_steps

    def cond(st: _State):
        return (st.t < t1) & (st.result == SUCCESS) & (st.num_steps < max_steps)

    zero = jnp.asarray(0, jnp.int32)
    init = _State(
        t=t0, z=z0, h=jnp.asarray(h_fixed if fixed else dt0, dtype), prev_inv_err=jnp.asarray(1.0, dtype),
        prev_rejected=jnp.asarray(False), save_index=zero,
        ys=jnp.full((nts + (0 if fixed else 1), n), jnp.inf, dtype),
        num_steps=zero, num_accepted=zero, num_rejected=zero, result=jnp.asarray(SUCCESS, jnp.int32),
    )  # fmt: skip
    # every step kept (checkpoints == max_steps) is equinox's special case without recomputation
    # and without the treeverse bookkeeping: M0 clutching's reverse gradient 0.80 s against
    # 2.00 s with equinox's default sqrt(2 max_steps) checkpoints (ros34pw2; bench/gradients.py)
    ck = max_steps if checkpoints is None else min(int(checkpoints), max_steps)
    final = eqxi.while_loop(cond, body, init, max_steps=max_steps, buffers=lambda st: st.ys, kind=kind,
                            **({"checkpoints": ck} if kind == "checkpointed" else {}))  # fmt: skip
    result = jnp.where(final.t >= t1, SUCCESS, jnp.where(final.result != SUCCESS, final.result, MAX_STEPS))
    return Result(final.ys[:nts], final.z, final.t, final.num_steps, final.num_accepted, final.num_rejected, result)

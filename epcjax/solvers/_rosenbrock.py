"""The Rosenbrock family as diffrax solvers: Rodas5P, Rodas4 (stiffly accurate, L-stable) and
the W-method ROS34PW2, one class per method with its tableau as data.

Why a Rosenbrock method: it is linearly implicit, so a step costs **one Jacobian and one
factorisation**, then one linear solve per stage, with no Newton iteration and no convergence
test; diffrax (0.7) ships no linearly implicit solver, only implicit Runge-Kutta methods that go
through a root finder. The classes here are `diffrax.AbstractAdaptiveSolver`s: they run inside
`diffrax.diffeqsolve` with any step-size controller, `SaveAt`, event and adjoint, and the fused
loop of `epcjax.solvers` (`_fused.integrate`, the default solve) takes the same objects and calls
the same `AbstractRosenbrock.rosenbrock_step`, so the stage equations, error estimate and dense
output exist once.

The step, in Hairer-Wanner's transformed form (HW IV.7 (7.25), as in OrdinaryDiffEq.jl):

    W = I / (h gamma) - J,     J = df/dz (finite differences, one vmapped evaluation)
    W k_i = f(t + c_i h, z + sum_j a_ij k_j) + sum_j (C_ij / h) k_j + d_i h df/dt
    z_new = z + sum_j a_sj k_j + k_s,   error estimate k_s   (Rodas)
    z_new = z + M K,   error estimate E K                      (methods given with M, E)

Dense output: y(t0 + th h) = (1 - th) z + th (z_new + (1 - th)(D0 + th (D1 + th D2))), with
D = H K (`dense_value`).
"""

from __future__ import annotations

from typing import Callable, ClassVar, NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..models.base import Sparsity
from ._linalg import arrow_form, auto_inverse, with_inverse_derivative


class Tableau(NamedTuple):
    """A Rosenbrock method in the transformed form (A, C, gamma, c, d) with dense-output rows H.

    ``M``/``E`` (optional): solution and error weights on the transformed stages,
    z_new = z + M @ K, err = E @ K; ``None`` is the Rodas convention (stiffly accurate, the
    embedded solution is the last stage's argument: z_new = z + A[-1] @ K + k_s, err = k_s).
    ``w_method``: the order holds for any matrix in W, so the Jacobian may be held constant for AD.
    """

    name: str
    A: np.ndarray  # (s, s) stage arguments z + A[i] @ K
    C: np.ndarray  # (s, s) stage couplings, divided by h
    gamma: float
    c: np.ndarray  # (s,) stage times
    d: np.ndarray  # (s,) df/dt coefficients
    H: np.ndarray  # (m, s) dense-output rows, m <= 3
    error_order: float  # order of the embedded solution
    M: np.ndarray | None = None
    E: np.ndarray | None = None
    w_method: bool = False
    order: int = 0  # order of the method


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
    return Tableau("rodas5p", A, C, 0.21193756319429014, c, d, H, 4.0, order=5)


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
    return Tableau("rodas4", A.astype(float), C, 0.25, c.astype(float), d.astype(float), H, 3.0, order=4)


def _from_gamma_form(name, alpha, Gamma, b, b_hat, b_interp, error_order, w_method, order) -> Tableau:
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
                   w_method, order)  # fmt: skip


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
    return _from_gamma_form("ros34pw2", alpha, Gamma, b, b_hat, b_interp, 2.0, True, 3)


def fd_jacobian(f, t, z, sparsity: Sparsity | None = None):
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


def combine(coefs: np.ndarray, Ks: list, like):
    """sum_j coefs[j] Ks[j] with the coefficients as Python constants (zeros skipped), so that
    the stage sums fuse with the vector field into one XLA kernel per stage."""
    acc = None
    for cf, k in zip(coefs, Ks):
        if cf != 0.0:
            term = float(cf) * k
            acc = term if acc is None else acc + term
    return jnp.zeros_like(like) if acc is None else acc


def dense_value(th, z, z_new, D):
    """The dense output at the step fraction ``th`` in [0, 1] (broadcasts over leading axes of
    ``th``); ``D`` the three coefficient vectors of `AbstractRosenbrock.rosenbrock_step` (a
    tuple or a (3, n) array)."""
    th1 = 1.0 - th
    return th1 * z + th * (z_new + th1 * (D[0] + th * (D[1] + th * D[2])))


class RosenbrockInterpolation(diffrax.AbstractLocalInterpolation):
    """The dense output of one Rosenbrock step (`dense_value`) as a diffrax local interpolation."""

    t0: Float[Array, ""]
    t1: Float[Array, ""]
    y0: Float[Array, " n"]
    y1: Float[Array, " n"]
    D: Float[Array, "3 n"]

    def evaluate(self, t0, t1=None, left: bool = True):
        del left
        if t1 is not None:
            return self.evaluate(t1) - self.evaluate(t0)
        th = (t0 - self.t0) / jnp.where(self.t1 > self.t0, self.t1 - self.t0, 1.0)
        return dense_value(th, self.y0, self.y1, self.D)


class AbstractRosenbrock(diffrax.AbstractAdaptiveSolver):
    """A Rosenbrock method for stiff ODEs ``dy/dt = f(t, y)`` (``diffrax.ODETerm``), usable in
    `diffrax.diffeqsolve` and in the fused loop of `epcjax.solvers`.

    Attributes:
        sparsity: a `Sparsity` of df/dy (fewer evaluations for the finite-difference Jacobian),
            or ``None`` (dense: 1 + n evaluations). The fused loop uses the model's own
            (`PlantModel.jacobian_sparsity`) when this is ``None``.
        linear_solver: ``"auto"`` (the default: W^-1 in the cheapest exact form the size and
            the sparsity allow, `auto_inverse`: in closed form up to 4 states, by blocks where
            states feed no rate, block by block where the sparsity declares an arrow structure
            as M0's does (1.5x an M0 batch and a single solve against LAPACK's 16x16), else
            LAPACK's up to 24 states, one matvec per stage; an LU factorisation above),
            ``"inverse"`` (LAPACK's dense inverse), ``"lu"`` or ``"arrow"`` (`arrow_inverse`;
            an error where the sparsity declares no arrow).
        autonomous: the vector field does not depend on t within a step (skip df/dt); true of
            the plants under a piecewise-constant input whose switching instants the step-size
            controller lands on (epcjax sets it there).
        rolled_stages: the stages as one loop over the tableau's rows (``True``), or unrolled
            (``False``), or ``None`` (the default): chosen by use. Unrolled stages fuse with the
            vector field into one kernel per stage (the fastest plain solve: a rolled M0 solve
            runs 1.3-1.6x longer); rolled ones put the vector field and its derivatives into the
            compiled program once instead of once per stage, so derivatives compile 1.6-3x as fast
            and, in reverse mode, also run faster (0.94x). ``None`` is therefore rolled under
            forward-mode AD (the fused loop with ``adjoint="forward"``) and, except for a W-method
            (whose backward pass is small), under reverse-mode AD of the default checkpointed
            loop (a custom VJP: run, the loop is unrolled; differentiated, its rolled twin; the
            two differ by rounding), unrolled otherwise (docs/performance.md "Compile time").

    The state must be a 1-D array. The Jacobian is by forward differences, not by AD: the
    step's derivatives then need no second derivatives of f (and for a W-method, whose order
    holds for any matrix in W, the Jacobian is held constant for AD: the tangent of a step is
    the same method applied to the sensitivity equation).
    """

    tableau: ClassVar[Tableau]
    term_structure: ClassVar = diffrax.ODETerm
    interpolation_cls: ClassVar[Callable[..., RosenbrockInterpolation]] = RosenbrockInterpolation

    sparsity: Sparsity | None = eqx.field(static=True, default=None)
    linear_solver: str = eqx.field(static=True, default="auto")
    autonomous: bool = eqx.field(static=True, default=False)
    rolled_stages: bool | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.linear_solver not in LINEAR_SOLVERS:
            raise ValueError(f"linear_solver must be one of {LINEAR_SOLVERS}, got {self.linear_solver!r}")
        if self.sparsity is not None and not isinstance(self.sparsity, Sparsity):
            raise TypeError(f"sparsity must be a Sparsity or None, got {type(self.sparsity).__name__}")

    @property
    def name(self) -> str:
        """The method's short name (``"rodas5p"``, ...), as written to files."""
        return self.tableau.name

    def order(self, terms) -> int:
        return self.tableau.order

    def error_order(self, terms) -> float:
        # local order of the error estimate: the embedded solution's order + 1
        return self.tableau.error_order + 1.0

    def init(self, terms, t0, t1, y0, args):
        return None

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        if jnp.ndim(y0) != 1:
            raise ValueError(f"{type(self).__name__} needs a 1-D state, got shape {jnp.shape(y0)}")
        # the stages at c_i = 1 are evaluated just before t1: a step that ends on an input's
        # switching instant (diffrax.ClipStepSizeController's jump_ts) sees the input of its start
        t_stop = jnp.maximum(jnp.nextafter(t1, t0), t0)
        y1, err, D = self.rosenbrock_step(lambda t, y: terms.vf(t, y, args), t0, y0, t1 - t0, t_stop,
                                          autonomous=self.autonomous, sparsity=self.sparsity,
                                          rolled=bool(self.rolled_stages))  # fmt: skip
        return y1, err, dict(y0=y0, y1=y1, D=jnp.stack(D)), None, diffrax.RESULTS.successful

    def rosenbrock_step(self, f, t, z, h, t_stop, *, autonomous: bool, sparsity: Sparsity | None,
                        rolled: bool = False):  # fmt: skip
        """One step of size ``h`` from ``(t, z)``: ``(z_new, err, D)``.

        Args:
            f: ``f(t, z) -> dz/dt``.
            t_stop: the latest stage time (stages are clamped to ``[t, t_stop]``).
            autonomous: f does not depend on t within the step (df/dt is skipped).
            sparsity: the `Sparsity` of df/dz for the finite-difference Jacobian, or ``None``.
            rolled: the stages as a loop over the tableau's rows (`rolled_stages`), else unrolled.
        Returns:
            the new state, the error estimate (same shape) and the three dense-output
            coefficient vectors (`dense_value`; a tuple, not stacked: the fused loop's kernels
            then read them without a copy).
        """
        tab = self.tableau
        s = tab.A.shape[0]
        dtype = z.dtype
        n = z.shape[0]
        H = np.zeros((3, s))
        H[: tab.H.shape[0]] = tab.H
        # One trace of the vector field serves every evaluation of the step (the Jacobian's, the
        # stages'), and AD's linearisations of it, which JAX caches per traced program: the trace
        # of a reverse-mode gradient of an M0 solve takes a third of the time. XLA inlines the
        # call, so the compiled program is the same.
        f = jax.jit(f)
        # (reusing f0 and J after a rejection, same t and z, was tried: no gain, the lax.cond
        # costs what the skipped evaluations save)
        f0, J = fd_jacobian(f, t, z, sparsity)
        if autonomous:
            ft = jnp.zeros_like(f0)
        else:
            tt = jnp.minimum(t + jnp.sqrt(jnp.finfo(dtype).eps) * jnp.maximum(jnp.abs(t), h), t_stop)
            dtt = tt - t
            ft = jnp.where(dtt > 0, (f(tt, z) - f0) / jnp.where(dtt > 0, dtt, 1.0), 0.0)
        if tab.w_method:
            # the order holds for any matrix in W (HW IV.7): J and df/dt held constant for AD make
            # the tangent of a step the same W-method applied to dS/dt = J S + df/dlambda. f0 is
            # evaluated once more on its own so that no tangent of the batched FD evaluation is
            # used and XLA drops them all.
            J = jax.lax.stop_gradient(J)
            ft = jax.lax.stop_gradient(ft)
            f0 = f(t, z)
        W = jnp.eye(n, dtype=dtype) / (h * tab.gamma) - J
        if self.linear_solver == "arrow":
            if sparsity is None or sparsity.border is None:
                raise ValueError(f"{type(self).__name__}(linear_solver='arrow') needs a Sparsity with a border "
                                 f"(an arrow structure, as M0 declares), got {sparsity!r}")  # fmt: skip
            Wi = with_inverse_derivative(arrow_form(sparsity))(W)
        elif self.linear_solver == "auto":
            Wi = auto_inverse(W, sparsity)
        elif self.linear_solver == "inverse":
            Wi = jnp.linalg.inv(W)
        else:
            Wi = None
        if Wi is None:
            lu = jax.scipy.linalg.lu_factor(W)

        def solve(r):  # a matvec with W^-1 where it was formed, else the LU's triangular solves
            return Wi @ r if Wi is not None else jax.scipy.linalg.lu_solve(lu, r)

        k0 = solve(f0 + (float(tab.d[0]) * h) * ft)
        if rolled:
            # one loop over the tableau's rows: the vector field appears once in the program
            A, C, c, d = (jnp.asarray(x, dtype) for x in (tab.A, tab.C, tab.c, tab.d))

            def stage(i, K):
                ti = jnp.clip(t + c[i] * h, t, t_stop)
                r = f(ti, z + A[i] @ K) + (C[i] @ K) / h
                if not autonomous:
                    r = r + (d[i] * h) * ft
                return K.at[i].set(solve(r))

            # rematerialised under reverse mode: the backward pass recomputes a stage instead of
            # stacking its intermediate values per iteration (1.3x instead of 1.8x the unrolled
            # gradient's run time); forward mode and plain solves are unaffected
            K = jax.lax.fori_loop(1, s, jax.checkpoint(stage), jnp.zeros((s, n), dtype).at[0].set(k0))
            Ks = [K[i] for i in range(s)]
        else:
            # The stages unrolled with the tableau's coefficients as Python constants: on the CPU
            # a step costs the number of kernels it launches, and the stage sums then fuse with
            # the vector field into one kernel per stage.
            Ks = [k0]
            for i in range(1, s):
                ti = jnp.clip(t + float(tab.c[i]) * h, t, t_stop)
                r = f(ti, z + combine(tab.A[i, :i], Ks, z)) + combine(tab.C[i, :i], Ks, z) / h
                if not autonomous and tab.d[i] != 0.0:
                    r = r + (float(tab.d[i]) * h) * ft
                Ks.append(solve(r))
        if tab.M is None:
            err = Ks[s - 1]
            z_new = z + combine(tab.A[s - 1], Ks, z) + err
        else:
            err = combine(tab.E, Ks, z)
            z_new = z + combine(tab.M, Ks, z)
        D = tuple(combine(H[m], Ks, z) for m in range(3))
        return z_new, err, D


class Rodas5P(AbstractRosenbrock):
    """Rodas5P (G. Steinebach, 2023): order 5 with an embedded order-4 solution, 8 stages,
    stiffly accurate, L-stable, dense output of order 4; coefficients as in OrdinaryDiffEq.jl.

    The default stiff solver of epcjax (M0, M1): about as many steps as Kvaerno5 on the plants,
    each a fraction of the cost (docs/performance.md).
    """

    tableau: ClassVar[Tableau] = _rodas5p()


class Rodas4(AbstractRosenbrock):
    """Rodas4 (Hairer & Wanner, 1996): order 4(3), 6 stages, stiffly accurate, L-stable, dense
    output of order 3."""

    tableau: ClassVar[Tableau] = _rodas4()


class ROS34PW2(AbstractRosenbrock):
    """ROS34PW2 (J. Rang and L. Angermann, 2005, BIT 45): a Rosenbrock-W method of order 3
    (embedded 2), 4 stages, stiffly accurate and L-stable, cubic dense output (PETSc TSROSW
    "ra34pw2"). A W-method: its Jacobian is held constant for AD, which makes S(t) and gradients
    exact for the discretisation without second derivatives of f (the derivative solver)."""

    tableau: ClassVar[Tableau] = _ros34pw2()


LINEAR_SOLVERS = ("auto", "inverse", "lu", "arrow")
ROSENBROCK_METHODS: dict[str, type[AbstractRosenbrock]] = {"rodas5p": Rodas5P, "rodas4": Rodas4, "ros34pw2": ROS34PW2}
TABLEAUS = {name: cls.tableau for name, cls in ROSENBROCK_METHODS.items()}

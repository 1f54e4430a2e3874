"""Parameter identification (the thesis' "future research", Section 6.3) with optax.

* **M0 from measurements.** `synthetic_dataset` makes a "measured" data set from M0 with
  perturbed true values of the unknown parameters (Table A.1 confidence UK), the validation
  output vector (2.69) y = [i_sl, i_bl, i_se, i_be, p_ch, x_pst, U_sup, p_sup] and Gaussian
  sensor noise with the accuracies of Table 2.7 (taken as one standard deviation of the full
  measurement span: 1 % of 4 A, 1.6 % of 16 bar, 2 % of 40 mm, 1 % of 100 V). `fit` recovers the
  parameters; `FitResult` reports them with their Gauss-Newton uncertainty and the L2 indices
  (2.76)-(2.77) before and after.
* **Model simplification as an optimisation.** `DeviationResidual` makes the L2 deviation
  (3.3) of p_ch and x_pst from an M0 trajectory a least-squares residual, so fitting M1's or
  M2's parameters to M0 minimises eps_p^2 + eps_x^2 (the indices of Fig. 3.7).

How the fit works. The parameters are fitted in log coordinates theta = log(lambda / lambda_0)
(positive, unit-free). Each evaluation runs the forward-mode sensitivity solve of
`epcjax.analysis.sensitivity` once: it gives the residual r and its Jacobian J = dr/dtheta together.
The loss is 0.5 |r|^2; its gradient J^T r feeds ``optax.lbfgs`` (with its zoom line search). Two
choices keep the fit affordable on a CPU:

1. *Preconditioning.* The optimiser works on phi with theta = theta_0 + L^-T phi, where
   L L^T = J_0^T J_0 + mu I is the (damped) Gauss-Newton matrix at the start: a fixed linear
   change of variables that makes the loss locally isotropic, so L-BFGS needs few iterations
   even when the parameters differ in sensitivity by orders of magnitude.
2. *One compilation.* The loss enters optax's jitted update through ``jax.pure_callback`` (with a
   ``custom_jvp`` carrying J^T r), so the expensive simulation is compiled once - the same
   executable as `epcjax.analysis.sensitivity`'s forward mode - instead of once per call site inside
   the line search.

Uncertainty: at the optimum Cov(theta) = (J^T J)^-1 with r whitened by the noise sigma, so
std(theta_k) is the relative standard deviation of lambda_k; the reduced chi^2 |r|^2 / (N - p)
should be about 1 if the noise model is right. Parameters whose columns of J vanish (e.g. the
piston stroke-limit stiffness c_pst when the stroke limits are never reached) or are collinear
with others (k_ht and A_ht enter only as their product) are reported by `identifiability` and
held fixed.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .deviation import l2_deviation
from ..inputs import DutySchedule
from ..models.base import PlantModel
from ..scenarios import M0_EXHAUSTED, N_SWITCH
from .sensitivity import Problem, forward_jacobian, with_adjoint, check_names
from ..solvers import SolverConfig

# Table A.1, confidence UK (unknown), as MODEL.md symbols.
UNKNOWN = ("alpha", "R_mag", "c_v", "k_v", "k_ht", "A_ht", "mu_pst", "k_pst", "c_pst")
# (2.69): the validation output vector of M0.
M0_OUTPUTS = ("i_sl", "i_bl", "i_se", "i_be", "p_ch", "x_pst", "U_sup", "p_sup")
# Table 2.7: accuracy [fraction of span] and span of the measured signals.
SENSOR_ACCURACY = {"i": (0.01, 4.0), "p": (0.016, 16e5), "x": (0.02, 0.04), "u": (0.01, 100.0)}
OUTPUT_SIGMA = {
    "i_sl": 0.04, "i_bl": 0.04, "i_se": 0.04, "i_be": 0.04,  # A
    "p_ch": 0.016 * 16e5, "p_sup": 0.016 * 16e5,  # Pa
    "x_pst": 0.02 * 0.04,  # m
    "U_sup": 0.01 * 100.0,  # V
}  # fmt: skip
# A default "true plant" for the synthetic M0 data: the UK parameters off their Table A.1 values.
DEFAULT_TRUTH_FACTORS = {"alpha": 0.92, "R_mag": 1.08, "k_v": 1.15, "k_ht": 1.25, "mu_pst": 0.9, "k_pst": 1.1}


def identification_schedule() -> DutySchedule:
    """A short test sequence that excites every output of (2.69): both load valves on
    [0.01, 0.07) s, both exhaust valves on [0.10, 0.16) s (horizon 0.2 s)."""
    return DutySchedule.from_pulses({"sl": [(0.01, 0.07)], "bl": [(0.01, 0.07)], "se": [(0.10, 0.16)],
                                     "be": [(0.10, 0.16)]}, pad_to=N_SWITCH)  # fmt: skip


def identification_problem(model: PlantModel, names: Sequence[str] = UNKNOWN, t1: float = 0.2,
                           n_save: int = 401) -> Problem:  # fmt: skip
    """The M0 identification run: `identification_schedule` from the exhausted rest state (2.73)."""
    if model.name != "m0":
        raise ValueError(f"the identification sequence is for M0, got {model.name}")
    if not 0.02 < t1 <= 1.0:
        raise ValueError(f"t1 must lie in (0.02, 1.0] s, got {t1}")
    return Problem(model=model, inputs=identification_schedule(), y0=jnp.asarray(M0_EXHAUSTED), t0=jnp.asarray(0.0),
                   t1=jnp.asarray(float(t1)), ts=jnp.linspace(0.0, t1, n_save), names=check_names(names))  # fmt: skip


def model_outputs(model: PlantModel, y):
    """The measured outputs of ``model`` along a trajectory ``y`` (n_t, n): (2.69) for M0,
    [p_ch, x_pst] for M1/M2. Returns (n_t, n_y)."""
    if model.name == "m0":
        from ..models.m0 import measured_outputs

        return jax.vmap(lambda yy: measured_outputs(yy, model.params))(y)
    return jnp.stack([y[:, 0], y[:, 2]], axis=-1)


def output_names(model: PlantModel) -> tuple[str, ...]:
    return M0_OUTPUTS if model.name == "m0" else ("p_ch", "x_pst")


class MeasurementResidual(eqx.Module):
    """r = (y_meas - y(lambda)) / sigma, flattened (n_t n_y,): whitened output errors."""

    y_meas: jax.Array
    sigma: jax.Array

    def __call__(self, model, y):
        return ((self.y_meas - model_outputs(model, y)) / self.sigma).reshape(-1)


class DeviationResidual(eqx.Module):
    """r with 0.5 |r|^2 = 0.5 sum_j eps_j^2, eps_j the L2 deviation (3.3) [%] of state j
    (``cols``) from the reference ``y_ref``, trapezoidal weights on the grid ``t``."""

    t: jax.Array
    y_ref: jax.Array  # (n_t, len(cols))
    cols: tuple[int, ...] = eqx.field(static=True)

    def __call__(self, model, y):
        T = self.t[-1] - self.t[0]
        dt = jnp.diff(self.t)
        w = jnp.concatenate([dt[:1] / 2, (dt[:-1] + dt[1:]) / 2, dt[-1:] / 2]) / T
        mean = jnp.sum(w[:, None] * self.y_ref, axis=0)
        e = (self.y_ref - y[:, jnp.asarray(self.cols)]) / mean
        return (100.0 * jnp.sqrt(w)[:, None] * e).T.reshape(-1)


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Measured outputs on a time grid.

    t [s] (n_t,); y (n_t, n_y) with noise; y_clean without; names of the outputs; sigma (n_y,)
    the noise standard deviations [SI]; truth: the parameter values that made it.
    """

    t: np.ndarray
    y: np.ndarray
    y_clean: np.ndarray
    names: tuple[str, ...]
    sigma: np.ndarray
    truth: dict[str, float]
    seed: int | None


def synthetic_dataset(problem: Problem, truth: dict[str, float], *, noise: bool = True, seed: int = 0,
                      config: SolverConfig | None = None) -> Dataset:  # fmt: skip
    """Outputs of ``problem.model`` with the parameters ``truth`` (SI values, by symbol), plus
    Gaussian noise of `OUTPUT_SIGMA` (Table 2.7) unless ``noise=False``."""
    from .. import params as P

    names = tuple(truth)
    check_names(names)
    model = eqx.tree_at(lambda m: m.params, problem.model, P.replace(problem.model.params, **truth))
    pr = eqx.tree_at(lambda q: q.model, problem, model)
    # The primal output of the forward-mode solve is the plain solution: reuse its executable.
    _, traj = forward_jacobian(pr, pr.nominal, with_adjoint(config, "forward"))
    traj.check("synthetic data")
    y = np.asarray(model_outputs(model, traj.y))
    onames = output_names(model)
    sigma = np.asarray([OUTPUT_SIGMA[n] for n in onames])
    rng = np.random.default_rng(seed)
    y_noisy = y + rng.standard_normal(y.shape) * sigma[None, :] if noise else y.copy()
    return Dataset(t=np.asarray(problem.ts), y=y_noisy, y_clean=y, names=onames, sigma=sigma,
                   truth={k: float(v) for k, v in truth.items()}, seed=seed if noise else None)  # fmt: skip


@eqx.filter_jit
def _residual_jacobian(residual, problem: Problem, lam, y, S):
    """r(lambda) and dr/dlambda from the trajectory y (n_t, n) and its sensitivity S (n_t, n, p)."""
    p = lam.shape[0]

    def r_of(l, yy):
        return residual(problem.model_at(l), yy)

    r = r_of(lam, y)
    cols = jax.vmap(lambda e, s: jax.jvp(r_of, (lam, y), (e, s))[1], in_axes=(0, 2), out_axes=1)(jnp.eye(p), S)
    return r, cols


def residual_and_jacobian(problem: Problem, residual, lam, config: SolverConfig):
    """(r, dr/dlambda (N, p), result code) by one forward-mode sensitivity solve."""
    S, traj = forward_jacobian(problem, jnp.asarray(lam, dtype=float), with_adjoint(config, "forward"))
    r, J = _residual_jacobian(residual, problem, jnp.asarray(lam, dtype=float), traj.y, S)
    return np.asarray(r), np.asarray(J), int(traj.result_code)


def identifiability(J_theta: np.ndarray, names: Sequence[str], rel_std_max: float = 1.0) -> dict:
    """Gauss-Newton analysis of a Jacobian dr/dtheta (theta = log lambda, r whitened):
    relative standard deviations, correlations, singular values, and which parameters are
    identifiable (finite std below ``rel_std_max`` and not collinear with the others)."""
    names = list(names)
    col = np.linalg.norm(J_theta, axis=0)
    H = J_theta.T @ J_theta
    sv = np.linalg.svd(J_theta, compute_uv=False)
    free = [k for k in range(len(names)) if col[k] > 1e-12 * max(col.max(), 1e-300)]
    # Drop parameters one at a time until the rest is well posed: first a parameter of a
    # (near-)null direction of J (collinear columns), then the one with the largest std.
    while free:
        Jf = J_theta[:, free] / col[free]
        _, s, Vt = np.linalg.svd(Jf, full_matrices=False)
        if s[-1] < 1e-7 * s[0]:
            free.pop(int(np.argmax(np.abs(Vt[-1]))))
            continue
        std = np.sqrt(np.diag(np.linalg.inv(H[np.ix_(free, free)])))
        worst = int(np.argmax(std))
        if std[worst] > rel_std_max:
            free.pop(worst)
            continue
        break
    std_all = np.full(len(names), np.inf)
    corr = np.full((len(names), len(names)), np.nan)
    if free:
        cov = np.linalg.inv(H[np.ix_(free, free)])
        s = np.sqrt(np.diag(cov))
        std_all[free] = s
        corr[np.ix_(free, free)] = cov / np.outer(s, s)
    return {"names": names, "column_norm": col, "singular_values": sv, "free": [names[k] for k in free],
            "fixed": [n for k, n in enumerate(names) if k not in free], "rel_std": std_all, "corr": corr}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class FitResult:
    """A fit: names, start/fitted/true values (SI), relative std (Gauss-Newton), correlations,
    loss history, L2 indices before/after, reduced chi^2, evaluations and wall time."""

    names: tuple[str, ...]
    free: tuple[str, ...]
    lam_init: np.ndarray
    lam_fit: np.ndarray
    lam_true: np.ndarray | None
    rel_std: np.ndarray
    corr: np.ndarray
    loss_history: list
    n_evaluations: int
    wall_s: float
    reduced_chi2: float
    converged: bool
    extra: dict

    def table(self) -> list[dict]:
        rows = []
        for k, n in enumerate(self.names):
            row = {"name": n, "init": float(self.lam_init[k]), "fit": float(self.lam_fit[k]),
                   "free": n in self.free, "rel_std": float(self.rel_std[k])}  # fmt: skip
            if self.lam_true is not None:
                row["true"] = float(self.lam_true[k])
                row["rel_error"] = float(self.lam_fit[k] / self.lam_true[k] - 1.0)
            rows.append(row)
        return rows

    def as_dict(self) -> dict:
        return {"parameters": self.table(), "free": list(self.free), "loss_history": list(map(float, self.loss_history)),
                "n_evaluations": self.n_evaluations, "wall_s": self.wall_s, "reduced_chi2": self.reduced_chi2,
                "converged": self.converged,
                "corr": {a: {b: float(self.corr[i, j]) for j, b in enumerate(self.names)} for i, a in enumerate(self.names)},
                **self.extra}  # fmt: skip


def _check_fit_options(*, max_iter, gtol, ftol, patience, damping) -> None:
    """ValueErrors naming the option, its value and the allowed range (concrete Python values)."""

    def is_int(v):
        return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))

    def is_real(v):
        return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_)) \
            and np.isfinite(v)  # fmt: skip

    if not is_int(max_iter) or max_iter < 0:
        raise ValueError(f"max_iter must be an integer >= 0, got {max_iter!r}")
    if not is_int(patience) or patience < 1:
        raise ValueError(f"patience must be an integer >= 1, got {patience!r}")
    for name, v in (("gtol", gtol), ("ftol", ftol)):
        if not is_real(v) or v < 0:
            raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
    if not is_real(damping) or damping <= 0:
        raise ValueError(f"damping must be a finite number > 0, got {damping!r}")


def fit(
    problem: Problem,
    residual,
    *,
    init: dict[str, float] | None = None,
    free: Sequence[str] | None = None,
    truth: dict[str, float] | None = None,
    config: SolverConfig | None = None,
    max_iter: int = 40,
    gtol: float = 1e-9,
    ftol: float = 1e-8,
    patience: int = 3,
    precondition: bool = True,
    damping: float = 1e-6,
    progress: bool = True,
) -> FitResult:
    """Least squares 0.5 |residual(model(lambda), y(lambda))|^2 over the parameters
    ``problem.names`` (``free`` of them; the rest stay at ``init``) with ``optax.lbfgs``.

    Args:
        residual: an equinox module ``residual(model, y) -> r`` (`MeasurementResidual`,
            `DeviationResidual`).
        init: start values by symbol (default: the model's values).
        truth: true values, only for reporting errors.
        max_iter: optimiser iterations; gtol: stop when |grad_phi| < gtol |grad_phi_0|;
            ftol, patience: stop when the loss has improved by less than ftol (relative) for
            ``patience`` iterations in a row (the loss then moves at the solver's noise level).
        precondition: optimise in Gauss-Newton-whitened coordinates (module docstring).
        damping: mu of the preconditioner, relative to the largest diagonal entry of J^T J.

    Raises ``ValueError`` before any solve for ``init`` symbols outside ``problem.names``, a
    non-finite start value, a free parameter whose start value is <= 0 (the log coordinates
    cannot move it), an empty, repeated or unknown ``free``, max_iter < 0, patience < 1,
    gtol or ftol < 0 or damping <= 0.
    """
    names = problem.names
    p = len(names)
    _check_fit_options(max_iter=max_iter, gtol=gtol, ftol=ftol, patience=patience, damping=damping)
    lam0 = np.array(problem.nominal, dtype=float)  # a writable copy (np.asarray of a jax array is read-only)
    from_init = set()
    if init is not None:
        if not isinstance(init, Mapping):
            raise ValueError(f"init must be a dict symbol -> start value, got {type(init).__name__} {init!r}")
        unknown = [n for n in init if n not in names]
        if unknown:
            raise ValueError(f"init sets {unknown}, which are not among the problem's parameters {names}")
        for n, v in init.items():
            k = names.index(n)
            try:
                lam0[k] = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"init[{n!r}] must be a finite number, got {v!r}") from None
            if not np.isfinite(lam0[k]):
                raise ValueError(f"init[{n!r}] must be a finite number, got {v!r}")
            from_init.add(n)
    if isinstance(free, str):
        raise ValueError(f"free must be a sequence of symbols, e.g. ({free!r},), got the string {free!r}")
    free = tuple(names) if free is None else tuple(free)
    if not free:
        raise ValueError(f"free must name at least one of the problem's parameters {names}, got ()")
    for n in free:
        if n not in names:
            raise ValueError(f"free parameter {n!r} is not among the problem's {names}")
    if len(set(free)) != len(free):
        raise ValueError(f"free parameters must be distinct, got {free}")
    for n in free:
        v = lam0[names.index(n)]
        if not (np.isfinite(v) and v > 0):
            where = f"init[{n!r}]" if n in from_init else f"the nominal value of free parameter {n!r}"
            raise ValueError(f"{where} must be finite and > 0 (fit works in log coordinates "
                             f"lambda = lambda_0 exp(theta)), got {float(v)!r}")  # fmt: skip
    fidx = np.asarray([names.index(n) for n in free], dtype=int)
    config = with_adjoint(config, "forward")
    start = time.perf_counter()
    n_eval = [0]

    def evaluate(theta_full):
        lam = lam0 * np.exp(theta_full)
        r, J, code = residual_and_jacobian(problem, residual, lam, config)
        n_eval[0] += 1
        if code != 0 or not np.all(np.isfinite(r)):
            return np.inf, None, r, J * lam[None, :], code
        return 0.5 * float(r @ r), None, r, J * lam[None, :], code  # J_theta = J_lambda diag(lambda)

    theta0 = np.zeros(p)
    v0, _, r0, Jt0, code0 = evaluate(theta0)
    if not np.isfinite(v0):
        raise RuntimeError(f"the start point does not solve (diffrax result {code0}) for {dict(zip(names, lam0))}")
    Jf = Jt0[:, fidx]
    H0 = Jf.T @ Jf
    if precondition:
        mu = damping * max(float(np.max(np.diag(H0))), 1e-300)
        L = np.linalg.cholesky(H0 + mu * np.eye(len(free)))
        M = np.linalg.inv(L).T  # theta_free = M phi
    else:
        M = np.eye(len(free))

    def theta_of(phi):
        th = np.zeros(p)
        th[fidx] = M @ np.asarray(phi, dtype=float)
        return th

    cache: dict = {}

    def host(phi):
        key = np.asarray(phi, dtype=float).tobytes()
        if key not in cache:
            v, _, r, Jt, _ = evaluate(theta_of(phi))
            g = (M.T @ (Jt[:, fidx].T @ r)) if np.isfinite(v) else np.full(len(free), np.nan)
            cache.clear()
            cache[key] = (np.float64(v), np.asarray(g, dtype=np.float64))
        return cache[key]

    shapes = (jax.ShapeDtypeStruct((), jnp.float64), jax.ShapeDtypeStruct((len(free),), jnp.float64))

    @jax.custom_jvp
    def loss(phi):
        return jax.pure_callback(host, shapes, phi)[0]

    @loss.defjvp
    def _loss_jvp(primals, tangents):
        v, g = jax.pure_callback(host, shapes, primals[0])
        return v, jnp.dot(g, tangents[0])

    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss)

    @jax.jit
    def step(phi, state):
        v, g = value_and_grad(phi, state=state)
        updates, state = opt.update(g, state, phi, value=v, grad=g, value_fn=loss)
        return optax.apply_updates(phi, updates), state, v, g

    phi = jnp.zeros(len(free))
    # Strong types from the start (init leaves a weak-typed counter): one compilation of `step`.
    state = jax.tree_util.tree_map(lambda a: jnp.array(a, dtype=a.dtype), jax.jit(opt.init)(phi))
    history = [v0]
    g0 = None
    converged = False
    stalled = 0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_iter, desc=f"fit {problem.model.name} ({len(free)} parameters)", unit="it")
    for it in range(max_iter):
        phi_new, state, v, g = step(phi, state)
        gn = float(jnp.linalg.norm(g))
        g0 = gn if g0 is None else g0
        history.append(float(v))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(v):.4g}", grad=f"{gn:.2g}")
        if not np.all(np.isfinite(np.asarray(phi_new))):
            break
        phi = phi_new
        if gn <= gtol * max(g0, 1e-300) or gn < 1e-14:
            converged = True
            break
        best = min(history[:-1])
        stalled = stalled + 1 if float(v) > best - ftol * abs(best) else 0
        if stalled >= patience:
            converged = True
            break
    if bar is not None:
        bar.close()
    theta = theta_of(phi)
    v, _, r, Jt, code = evaluate(theta)
    history.append(v)
    lam_fit = lam0 * np.exp(theta)
    Jf = Jt[:, fidx]
    cov = np.linalg.pinv(Jf.T @ Jf, rcond=1e-14)
    std = np.full(p, 0.0)
    std[fidx] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    corr = np.full((p, p), np.nan)
    s = std[fidx]
    with np.errstate(invalid="ignore", divide="ignore"):
        corr[np.ix_(fidx, fidx)] = cov / np.outer(s, s)
    dof = max(r.size - len(free), 1)
    lam_true = None
    if truth is not None:
        lam_true = np.asarray([float(truth.get(n, lam0[k])) for k, n in enumerate(names)])
    return FitResult(names=tuple(names), free=free, lam_init=lam0, lam_fit=lam_fit, lam_true=lam_true, rel_std=std,
                     corr=corr, loss_history=history, n_evaluations=n_eval[0], wall_s=time.perf_counter() - start,
                     reduced_chi2=float(r @ r / dof), converged=converged,
                     extra={"final_result_code": code, "grad_norm_final": float(gn) if max_iter else 0.0})  # fmt: skip


def l2_indices(t, y_ref, y, names: Sequence[str]) -> dict[str, float]:
    """(2.76) per output [%] and the partial error (2.77) ``"partial"``; outputs whose reference
    mean is 0 (an unused valve) get nan."""
    t = np.asarray(t)
    out = {}
    for j, n in enumerate(names):
        ref = np.asarray(y_ref)[:, j]
        mean = np.trapezoid(ref, t) / (t[-1] - t[0])
        out[n] = float(l2_deviation(t, ref, np.asarray(y)[:, j])) if abs(mean) > 0 else float("nan")
    vals = np.asarray([v for v in out.values() if np.isfinite(v)])
    out["partial"] = float(np.sqrt(np.sum(vals**2)))
    return out


def simulate_outputs(problem: Problem, lam, config: SolverConfig | None = None) -> np.ndarray:
    """Outputs (n_t, n_y) of the problem's model at ``lam``."""
    S, traj = forward_jacobian(problem, jnp.asarray(lam, dtype=float), with_adjoint(config, "forward"))
    return np.asarray(model_outputs(problem.model_at(jnp.asarray(lam, dtype=float)), traj.y))

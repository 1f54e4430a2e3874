"""Sensitivity functions S(t) = dx(t)/dlambda (Section 4.5, (4.34)-(4.40)), gradients, indices.

Three independent ways to the same S(t) on the output grid of a solve:

* **forward** - ``jax.jacfwd`` through the solve (forward mode): one tangent per parameter, the
  natural choice for a few parameters and many outputs.
* **reverse** - ``jax.jacrev`` through the solve with the checkpointed adjoint: one cotangent per
  output; for a scalar objective `gradient` gives ``jax.value_and_grad`` (one backward pass).
* **equation** - the sensitivity equation (4.38), dS/dt = A(t) S + B(t), S(t0) = 0, integrated
  with the state as one augmented ODE by the same `epcjax.solve`; A = df/dx and B = df/dlambda
  (4.37) come from autodiff of the closed-loop vector field f(t, x, u(t, x), lambda) (the input
  may depend on the state, e.g. sigma_max(p_ch)).

`finite_difference` is the central-difference check (run it at a tight tolerance).

λ is any subset of the parameters and disturbances addressed by MODEL.md symbol
(`epcjax.params.names`: ``"A_pst"``, ``"V_d"``, ``"k_pst"``, ``"p_amb"``, ``"T_amb"``, ...).
The initial state is fixed (independent of λ), so S(t0) = 0 as in (4.38).

`normed_index` is the normed sensitivity (4.40):
``s_ij = sqrt(1/T int S_ji(t)^2 dt) * lambda_i / (x_j,max - x_j,min)`` (dimensionless; the
thesis plots it in %).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .. import params as P
from ..validation import is_concrete
from ..inputs import Input, adapt_to_model
from ..models.base import PlantModel
from ..solvers import FilterJit, SolverConfig, Trajectory, result_from_code, solve  # FilterJit: the solves' CPU options

# Fig. 4.2 / (4.39): the parameters and disturbances of the thesis' sensitivity analysis.
FIG42_PARAMS: tuple[str, ...] = ("A_pst", "T_amb", "V_d", "k_pst", "m_pst", "p_amb")
# Section 4.6: the thesis' ordering, most to least influential.
THESIS_ORDER: tuple[str, ...] = ("A_pst", "V_d", "p_amb", "T_amb", "m_pst", "k_pst")
METHODS = ("forward", "reverse", "equation", "fd")


def check_names(names: Sequence[str]) -> tuple[str, ...]:
    """Validate parameter symbols; raise ``KeyError`` naming the bad one and the allowed ones."""
    names = tuple(names)
    known = P.names()
    for n in names:
        if n not in known:
            raise KeyError(f"unknown parameter {n!r}; allowed: {', '.join(known)}")
    if len(set(names)) != len(names):
        raise ValueError(f"parameter names must be distinct, got {names}")
    if not names:
        raise ValueError("need at least one parameter name")
    return names


def model_at(model: PlantModel, names: tuple[str, ...], lam) -> PlantModel:
    """``model`` with parameters ``names`` set to ``lam`` (works on tracers)."""
    new = P.replace(model.params, **{n: lam[k] for k, n in enumerate(names)})
    return eqx.tree_at(lambda m: m.params, model, new)


class Problem(eqx.Module):
    """A solve whose parameters ``names`` are the variables λ.

    Attributes:
        model: the plant at its nominal parameters.
        inputs: the input (already adapted to the model).
        y0: initial state (SI units), independent of λ.
        t0, t1: time span [s]; ts: output grid [s], shape (n_t,).
        names: the parameter symbols λ (static).

    (No scenario label: a static string would be part of the compilation key, and the two
    maximal-flow runs would not share their executables.)
    """

    model: PlantModel
    inputs: Input
    y0: Float[Array, " n"]
    t0: Float[Array, ""]
    t1: Float[Array, ""]
    ts: Float[Array, " n_t"]
    names: tuple[str, ...] = eqx.field(static=True)

    @property
    def nominal(self) -> Array:
        """λ at the model's parameters, shape (p,)."""
        return jnp.stack([jnp.asarray(P.get(self.model.params, n), dtype=float) for n in self.names])

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.model.state_names

    def model_at(self, lam) -> PlantModel:
        return model_at(self.model, self.names, lam)


def make_problem(
    model: PlantModel,
    scenario: str,
    names: Sequence[str] = FIG42_PARAMS,
    *,
    t0: float | None = None,
    t1: float | None = None,
    n_save: int = 201,
) -> Problem:
    """A `Problem` for a named scenario of MODEL.md 6 (``t0``/``t1`` cut a part of it) [s]."""
    from ..scenarios import get_scenario

    names = check_names(names)
    setup = get_scenario(scenario).setup(model.name)
    t0 = setup.t0 if t0 is None else float(t0)
    t1 = setup.t1 if t1 is None else float(t1)
    if not t1 > t0:
        raise ValueError(f"need t1 > t0, got t0 = {t0} s, t1 = {t1} s")
    if n_save < 2:
        raise ValueError(f"n_save must be >= 2, got {n_save}")
    return Problem(
        model=model,
        inputs=canonical_input(adapt_to_model(setup.inputs, model)),
        y0=jnp.asarray(setup.y0, dtype=float),
        t0=jnp.asarray(t0, dtype=float),
        t1=jnp.asarray(t1, dtype=float),
        ts=jnp.linspace(t0, t1, n_save),
        names=names,
    )


def canonical_input(inputs: Input) -> Input:
    """`MaxMassFlow` (whose direction is static) as the equal `IdealValveFlow` of all valves of
    one direction fully open: sigma_max = (A_eff,s + A_eff,b) xi_l, sigma_min = -(A_eff,s +
    A_eff,b) xi_e (Section 5.3.2, (3.17)). Both directions then share one compiled solve."""
    from ..inputs import DutySchedule, IdealValveFlow, MaxMassFlow

    if isinstance(inputs, MaxMassFlow):
        md = [1.0, 1.0, 0.0, 0.0] if inputs.direction == 1 else [0.0, 0.0, 1.0, 1.0]
        return IdealValveFlow(DutySchedule.constant(md))
    return inputs


def trajectory(problem: Problem, lam, config: SolverConfig) -> Trajectory:
    """The solve at parameters ``lam`` (never throws: inspect ``result_code``)."""
    return solve(problem.model_at(lam), problem.inputs, problem.y0, problem.t1, t0=problem.t0,
                 ts=problem.ts, config=config, throw=False)  # fmt: skip


def with_adjoint(config: SolverConfig | None, adjoint: str) -> SolverConfig:
    config = SolverConfig() if config is None else config
    return config if config.adjoint == adjoint else dataclasses.replace(config, adjoint=adjoint)


@FilterJit
def plain_batch(problem: Problem, lams, config: SolverConfig) -> Trajectory:
    return jax.vmap(lambda lam: trajectory(problem, lam, config))(lams)


@FilterJit
def forward_jacobian(problem: Problem, lam, config: SolverConfig):
    def f(l):
        tr = trajectory(problem, l, config)
        return tr.y, tr

    return jax.jacfwd(f, has_aux=True)(lam)  # (S (n_t, n, p), Trajectory)


@FilterJit
def reverse_jacobian(problem: Problem, lam, config: SolverConfig):
    def f(l):
        tr = trajectory(problem, l, config)
        return tr.y, tr

    return jax.jacrev(f, has_aux=True)(lam)


class _Passthrough(Input):
    """Hands the solver the inner input's jump times; the augmented model evaluates the input."""

    inner: Input

    def __call__(self, t, y, model):
        return jnp.zeros(())

    def jump_times(self):
        return self.inner.jump_times()


class SensitivityODE(eqx.Module):
    """The state x and the sensitivities S as one ODE: (4.36)-(4.38).

    State ``[x (n), S.ravel() (n p)]`` in SI units (S[i, k] = dx_i/dlambda_k). The solver scales
    S[i, k] by ``x_scale_i / |lambda_k|``, so one rtol/atol means the same for every entry.
    A S + B is evaluated column by column as the directional derivative of the closed-loop
    vector field along (S e_k, e_k) - the same product as forming A = df/dx and B = df/dlambda
    (4.37) by ``jacfwd``, without the n x n matrix.
    """

    base: PlantModel
    inner: Input
    lam: Float[Array, " p"]
    names: tuple[str, ...] = eqx.field(static=True)

    name: ClassVar[str] = "sens"
    input_kind: ClassVar[str] = "augmented"

    @property
    def n_base(self) -> int:
        return self.base.n_states

    @property
    def state_names(self) -> tuple[str, ...]:
        s = tuple(f"d{x}/d{n}" for x in self.base.state_names for n in self.names)
        return tuple(self.base.state_names) + s

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def state_scale(self):
        xs = jnp.asarray(self.base.state_scale, dtype=float)
        lam = jax.lax.stop_gradient(jnp.abs(self.lam))
        lam = jnp.where(lam > 0, lam, 1.0)
        return jnp.concatenate([xs, (xs[:, None] / lam[None, :]).reshape(-1)])

    def closed_loop(self, t, x, lam):
        """f(t, x, u(t, x), lambda) [SI units per s]."""
        m = model_at(self.base, self.names, lam)
        return m.vector_field(t, x, self.inner(t, x, m))

    def vector_field(self, t, Y, _u):
        n, p = self.n_base, len(self.names)
        x, S = Y[:n], Y[n:].reshape(n, p)
        fx = self.closed_loop(t, x, self.lam)

        def column(s_k, e_k):  # A s_k + B e_k, (4.38)
            return jax.jvp(lambda xx, ll: self.closed_loop(t, xx, ll), (x, self.lam), (s_k, e_k))[1]

        dS = jax.vmap(column, in_axes=(1, 0), out_axes=1)(S, jnp.eye(p, dtype=fx.dtype))
        return jnp.concatenate([fx, dS.reshape(-1)])


@FilterJit
def _equation(problem: Problem, lam, config: SolverConfig) -> Trajectory:
    n, p = problem.model.n_states, len(problem.names)
    aug = SensitivityODE(base=problem.model_at(lam), inner=problem.inputs, lam=lam, names=problem.names)
    Y0 = jnp.concatenate([problem.y0, jnp.zeros(n * p)])  # S(t0) = 0 (4.38)
    return solve(aug, _Passthrough(problem.inputs), Y0, problem.t1, t0=problem.t0, ts=problem.ts,
                 config=config, throw=False)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class SensitivityResult:
    """S(t) on the output grid.

    Attributes:
        t: output times [s], (n_t,). y: states (n_t, n) [SI]. S: dx/dlambda, (n_t, n, p) [SI].
        lam: the nominal values of λ (SI units), (p,).
        state_names, param_names: labels; method: how S was computed; wall_s: wall time of the
        call [s] (incl. compilation on a first call); num_steps: solver steps; result_code: 0 = ok.
    """

    t: np.ndarray
    y: np.ndarray
    S: np.ndarray
    lam: np.ndarray
    state_names: tuple[str, ...]
    param_names: tuple[str, ...]
    method: str
    wall_s: float
    num_steps: int
    result_code: int

    def normed(self) -> np.ndarray:
        """(4.40), shape (p, n): s_ij for parameter i and state j [-]."""
        return np.asarray(normed_index(self.t, self.y, self.S, self.lam))

    def normed_dict(self) -> dict[str, dict[str, float]]:
        s = self.normed()
        return {pn: {sn: float(s[i, j]) for j, sn in enumerate(self.state_names)}
                for i, pn in enumerate(self.param_names)}  # fmt: skip

    def save(self, out: str | Path) -> list[Path]:
        """``out/sensitivity.npz`` (t, S, y, lam, state_names, param_names) and ``out/normed.json``."""
        from ..io import write_json

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        npz = out / "sensitivity.npz"
        np.savez(npz, t=self.t, S=self.S, y=self.y, lam=self.lam, state_names=np.asarray(self.state_names),
                 param_names=np.asarray(self.param_names), method=np.asarray(self.method))  # fmt: skip
        return [npz, write_json(out / "normed.json", self.normed_dict())]


def _result(problem, traj, S, lam, method, wall) -> SensitivityResult:
    code = int(np.max(np.asarray(traj.result_code)))
    return SensitivityResult(
        t=np.asarray(problem.ts), y=np.asarray(traj.y), S=np.asarray(S), lam=np.asarray(lam),
        state_names=tuple(problem.state_names), param_names=tuple(problem.names), method=method,
        wall_s=wall, num_steps=int(np.max(np.asarray(traj.num_steps))), result_code=code,
    )  # fmt: skip


def _check(problem: Problem, res: SensitivityResult) -> SensitivityResult:
    if res.result_code != 0:
        from ..solvers import result_message

        raise RuntimeError(
            f"{problem.model.name.upper()} {res.method} sensitivity (t0 = {float(problem.t0)} s, t1 = "
            f"{float(problem.t1)} s, {', '.join(problem.names)}): solve failed "
            f"with diffrax result {res.result_code} ({result_message(res.result_code).splitlines()[0]})"
        )
    if not np.all(np.isfinite(res.S)):
        raise RuntimeError(f"{problem.model.name.upper()} {res.method} sensitivity is not finite")
    return res


def sensitivity(problem: Problem, method: str = "forward", config: SolverConfig | None = None,
                lam=None, *, check: bool = True, **fd_kwargs) -> SensitivityResult:  # fmt: skip
    """S(t) = dx(t)/dlambda by ``method`` (``"forward"``, ``"reverse"``, ``"equation"``, ``"fd"``).

    ``config`` gives the tolerances and the solver; the adjoint it needs is set here. ``lam``
    defaults to the model's values. Raises ``RuntimeError`` if the solve fails (``check``).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    lam = problem.nominal if lam is None else jnp.asarray(lam, dtype=float)
    if lam.shape != (len(problem.names),):
        raise ValueError(f"lam needs shape ({len(problem.names)},) for {problem.names}, got {lam.shape}")
    start = time.perf_counter()
    if method == "forward":
        S, traj = forward_jacobian(problem, lam, with_adjoint(config, "forward"))
    elif method == "reverse":
        S, traj = reverse_jacobian(problem, lam, with_adjoint(config, "recursive"))
    elif method == "equation":
        n, p = problem.model.n_states, len(problem.names)
        aug = _equation(problem, lam, with_adjoint(config, "recursive"))
        traj = Trajectory(t=aug.t, y=aug.y[:, :n], y_final=aug.y_final[:n], result=aug.result,
                          t_reached=aug.t_reached, num_steps=aug.num_steps, num_accepted=aug.num_accepted,
                          num_rejected=aug.num_rejected, model_name=problem.model.name,
                          state_names=problem.model.state_names, path=aug.path)  # fmt: skip
        S = aug.y[:, n:].reshape(-1, n, p)
    else:
        return finite_difference(problem, config, lam=lam, check=check, **fd_kwargs)
    S = jax.block_until_ready(S)
    res = _result(problem, traj, S, lam, method, time.perf_counter() - start)
    return _check(problem, res) if check else res


def finite_difference(problem: Problem, config: SolverConfig | None = None, *, lam=None,
                      rel_step: float = 1e-4, primal: str = "plain", check: bool = True) -> SensitivityResult:  # fmt: skip
    """Central differences (y(lam + h e_k) - y(lam - h e_k)) / (2 h), h = ``rel_step`` |lam_k|.

    The error is O(h^2) truncation plus (solver error)/h: with rtol = atol = 1e-12 and
    h = 1e-4 |lam| both are about 1e-8 relative; at the working tolerance 1e-6 the solver
    error dominates (1e-2 relative), so always pass a tight ``config``.
    ``primal="plain"`` solves the 2p perturbed problems as one vmapped batch;
    ``primal="forward"`` reuses the forward-mode executable (its primal output is the plain
    solution) and saves a compilation where that one exists already.
    """
    if not (0 < rel_step < 0.1):
        raise ValueError(f"rel_step must lie in (0, 0.1), got {rel_step}")
    lam = problem.nominal if lam is None else jnp.asarray(lam, dtype=float)
    p = lam.shape[0]
    h = rel_step * jnp.where(jnp.abs(lam) > 0, jnp.abs(lam), 1.0)
    E = jnp.eye(p) * h[None, :]
    lams = jnp.concatenate([lam[None] + E, lam[None] - E, lam[None]])  # (2p + 1, p), centre last
    start = time.perf_counter()
    if primal == "plain":
        batch = plain_batch(problem, lams, with_adjoint(config, "recursive"))
    elif primal == "forward":
        cfg = with_adjoint(config, "forward")
        batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[forward_jacobian(problem, l, cfg)[1] for l in lams])
    else:
        raise ValueError(f"primal must be 'plain' or 'forward', got {primal!r}")
    ys = batch.y
    S = jnp.moveaxis((ys[:p] - ys[p : 2 * p]) / (2.0 * h[:, None, None]), 0, -1)  # (n_t, n, p)
    traj = Trajectory(t=batch.t[-1], y=ys[-1], y_final=batch.y_final[-1], result=result_from_code(jnp.max(batch.result_code)),
                      t_reached=jnp.min(batch.t_reached), num_steps=jnp.max(batch.num_steps),
                      num_accepted=batch.num_accepted[-1], num_rejected=batch.num_rejected[-1],
                      model_name=problem.model.name, state_names=problem.model.state_names, path=batch.path)  # fmt: skip
    res = _result(problem, traj, jax.block_until_ready(S), lam, "fd", time.perf_counter() - start)
    return _check(problem, res) if check else res


def gradient(problem: Problem, objective: Callable[[Trajectory], Array], config: SolverConfig | None = None,
             lam=None) -> tuple[Array, Array]:  # fmt: skip
    """(J, dJ/dlambda) of a scalar ``objective(trajectory)`` by reverse mode (``jax.value_and_grad``
    with the default checkpointed adjoint)."""
    lam = problem.nominal if lam is None else jnp.asarray(lam, dtype=float)
    if lam.shape != (len(problem.names),):
        raise ValueError(f"lam needs shape ({len(problem.names)},) for {problem.names}, got {lam.shape}")
    return _value_and_grad(problem, objective, lam, with_adjoint(config, "recursive"))


@FilterJit
def _value_and_grad(problem, objective, lam, config):
    return jax.value_and_grad(lambda l: objective(trajectory(problem, l, config)))(lam)


def normed_index(t, y, S, lam):
    """Normed sensitivity (4.40), shape (p, n):

    s_ij = sqrt(1/T int_t0^t1 S_ji(t)^2 dt) * lambda_i / (x_j,max - x_j,min),

    T = t1 - t0, trapezoidal rule on the output grid. A state that does not move
    (x_max = x_min) gets 0. Shapes: t (n_t,), y (n_t, n), S (n_t, n, p), lam (p,); raises
    ``ValueError`` for other shapes, fewer than 2 time points or (concrete ``t``) t[-1] <= t[0].
    """
    shapes = tuple(np.shape(a) for a in (t, y, S, lam))
    st, sy, sS, sl = shapes
    if len(st) != 1 or st[0] < 2:
        raise ValueError(f"t must be a 1-d time grid with at least 2 points, got shape {st}")
    n_t = st[0]
    if len(sS) != 3 or sS[0] != n_t:
        raise ValueError(f"S must have shape (n_t, n, p) = ({n_t}, n, p) to match t, got {sS}")
    if sy != sS[:2]:
        raise ValueError(f"y must have shape (n_t, n) = {sS[:2]} to match S {sS}, got {sy}")
    if sl != sS[2:]:
        raise ValueError(f"lam must have shape (p,) = {sS[2:]} to match S {sS}, got {sl}")
    if is_concrete(t):
        tt = np.asarray(t, dtype=float)
        if not (np.isfinite(tt[0]) and np.isfinite(tt[-1]) and tt[-1] > tt[0]):
            raise ValueError(f"t must span a positive finite interval (t[-1] > t[0]), got t[0] = {float(tt[0])!r}, "
                             f"t[-1] = {float(tt[-1])!r}")  # fmt: skip
    return _normed_index(t, y, S, lam)


@jax.jit
def _normed_index(t, y, S, lam):
    t, y, S, lam = (jnp.asarray(a, dtype=float) for a in (t, y, S, lam))
    T = t[-1] - t[0]
    rms = jnp.sqrt(jnp.trapezoid(S**2, t, axis=0) / T)  # (n, p)
    span = jnp.max(y, axis=0) - jnp.min(y, axis=0)  # (n,)
    safe = jnp.where(span > 0, span, 1.0)
    s = rms * jnp.abs(lam)[None, :] / safe[:, None]
    return jnp.where(span[:, None] > 0, s, 0.0).T


def ranking(scores: dict[str, float]) -> list[str]:
    """Parameter names ordered from the largest to the smallest score."""
    return sorted(scores, key=lambda k: -scores[k])


def kendall_tau(order_a: Sequence[str], order_b: Sequence[str]) -> float:
    """Kendall rank correlation of two orderings of the same names (1 = identical, -1 = reversed).

    Raises ``ValueError`` if an ordering repeats a name or the two hold different names.
    """
    order_a, order_b = list(order_a), list(order_b)
    for label, order in (("order_a", order_a), ("order_b", order_b)):
        dup = sorted({n for n in order if order.count(n) > 1})
        if dup:
            raise ValueError(f"{label} repeats {dup}: an ordering names each item once, got {order}")
    only_a = [n for n in order_a if n not in order_b]
    only_b = [n for n in order_b if n not in order_a]
    if only_a or only_b:
        raise ValueError(f"kendall_tau needs two orderings of the same names: only in order_a {only_a}, "
                         f"only in order_b {only_b}")  # fmt: skip
    a = {n: i for i, n in enumerate(order_a)}
    b = {n: i for i, n in enumerate(order_b)}
    names = list(a)
    conc = disc = 0
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            s = (a[names[i]] - a[names[j]]) * (b[names[i]] - b[names[j]])
            conc += s > 0
            disc += s < 0
    return (conc - disc) / max(conc + disc, 1)


def figure_4_2(results: dict[str, SensitivityResult], path: str | Path, title: str = "") -> Path:
    """Bar plot like Fig. 4.2: normed sensitivity [%] of each state per parameter, one panel per run."""
    from ..plots import pyplot, save

    plt = pyplot()
    n = len(results)
    fig, axes = plt.subplots(1, n, figsize=(6.5 * n, 4.2), squeeze=False)
    colors = ("tab:blue", "tab:green", "tab:red", "tab:orange", "tab:purple")
    for ax, (label, res) in zip(axes[0], results.items()):
        s = 100.0 * res.normed()  # (p, n)
        x = np.arange(len(res.param_names))
        w = 0.8 / len(res.state_names)
        for j, sn in enumerate(res.state_names):
            ax.bar(x + (j - (len(res.state_names) - 1) / 2) * w, s[:, j], w, label=f"{sn}$^{{sens}}$",
                   color=colors[j % len(colors)])  # fmt: skip
        ax.set_xticks(x, res.param_names)
        ax.set_ylabel("normed sensitivity (4.40) [%]")
        ax.set_title(label)
        ax.grid(alpha=0.3, axis="y")
        ax.legend()
    return save(fig, path, suptitle=title)

"""Evaluation tricks for the solver's hot path (used by `epcjax.solve`, never by the physics).

The plant's vector field is evaluated ~10-20 times per solver step. On a CPU the cost of one
evaluation is dominated by the number of XLA kernels it launches, not by arithmetic, and two
pieces of the plain evaluation launch many small kernels for little work:

* the **input schedule lookup** (``jnp.searchsorted`` over the switching instants, a small
  while loop) although the input is constant on a solver step (steps never straddle a switch);
* the **PCHIP load characteristic** (`~epcjax.characteristic.PchipTable`, via interpax): a binary
  search plus the knot slopes recomputed at every call.

`prepare_model` swaps the model's `PchipTable` for `FastPchip`, the same piecewise-cubic Hermite
interpolant with its per-interval coefficients computed once per solve (from interpax's own knot
slopes: identical to 4e-12 N, differentiable in the knot values) and a branchless cell lookup;
`hold` replaces a piecewise-constant input by its value on the current step. Both are exact
rewrites of the same function, not approximations; the model files stay as they are.
"""

from __future__ import annotations

import equinox as eqx
import interpax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..characteristic import LoadCharacteristic, PchipTable
from ..inputs import DutySchedule, IdealValveFlow, Input, MassFlowSchedule


class FastPchip(LoadCharacteristic):
    """`PchipTable` with precomputed Hermite coefficients (the hot-path twin; same values).

    ``coef[j] = (c0, c1, c2, c3)``: Fl = c0 + c1 s + c2 s^2 + c3 s^3 with s = (x - x_j) / (x_{j+1} - x_j).
    """

    x_knots: Float[Array, " n"]
    coef: Float[Array, "n1 4"]
    f_end: Float[Array, " 2"]
    s_end: Float[Array, " 2"]
    scale: Float[Array, ""]
    is_fl2: bool = eqx.field(static=True, default=False)

    @classmethod
    def of(cls, table: PchipTable) -> "FastPchip":
        x, F = table.x_knots, table.F_knots
        d = interpax.approx_df(x, F, "monotonic", 0)  # the knot slopes interpax itself uses
        dx = x[1:] - x[:-1]
        f0, f1, d0, d1 = F[:-1], F[1:], d[:-1] * dx, d[1:] * dx
        coef = jnp.stack([f0, d0, 3.0 * (f1 - f0) - 2.0 * d0 - d1, 2.0 * (f0 - f1) + d0 + d1], axis=-1)
        return cls(x, coef, jnp.stack([F[0], F[-1]]), jnp.stack([d[0], d[-1]]), table.scale, table.is_fl2)

    @property
    def merged(self) -> bool:
        return self.is_fl2

    def force(self, x):
        x = jnp.asarray(x, dtype=float)
        xk = self.x_knots
        n = xk.shape[0]
        j = jnp.clip(jnp.sum(x[..., None] >= xk[1:-1], axis=-1), 0, n - 2)  # cell, no search loop
        x0 = xk[j]
        s = (jnp.clip(x, xk[0], xk[-1]) - x0) / (xk[j + 1] - x0)
        c = self.coef[j]
        inner = c[..., 0] + s * (c[..., 1] + s * (c[..., 2] + s * c[..., 3]))
        below = self.f_end[0] + self.s_end[0] * (x - xk[0])
        above = self.f_end[1] + self.s_end[1] * (x - xk[-1])
        return self.scale * jnp.where(x < xk[0], below, jnp.where(x > xk[-1], above, inner))


def prepare_model(model):
    """``model`` with its PCHIP load table replaced by `FastPchip` (other models unchanged)."""
    params = getattr(model, "params", None)
    load = getattr(params, "load", None)
    if type(load) is PchipTable:
        return eqx.tree_at(lambda m: m.params.load, model, FastPchip.of(load))
    return model


class _HeldDuty(DutySchedule):
    """A duty schedule frozen to its value on one solver step (no lookup)."""

    def value_at(self, t):
        return self.values[0]


class _HeldMassFlow(MassFlowSchedule):
    def value_at(self, t):
        return self.values[0]


def _value_on_step(schedule, t):
    # the interval of [t, next switch): right-continuous, like PiecewiseConstant.value_at
    return schedule.values[jnp.sum(schedule.t_switch <= t)]


def hold(inputs: Input, t) -> Input | None:
    """The input on the solver step that starts at ``t`` (steps never straddle a switching
    instant), as an input without a time lookup; ``None`` for inputs it does not know (those
    are evaluated at the stage times as they are)."""
    if type(inputs) is DutySchedule:
        return _HeldDuty(jnp.zeros((0,)), _value_on_step(inputs, t)[None], allow_ic1=True)
    if type(inputs) is MassFlowSchedule:
        return _HeldMassFlow(jnp.zeros((0,)), _value_on_step(inputs, t)[None])
    if type(inputs) is IdealValveFlow:
        held = hold(inputs.duty, t)
        return None if held is None else IdealValveFlow(held)
    return None


def time_independent(model, inputs: Input) -> bool:
    """Whether dy/dt does not depend on t explicitly within a step (the Rosenbrock stages then
    need no df/dt): the package's plants under an input `hold` knows, or a `MaxMassFlow`."""
    from ..inputs import MaxMassFlow
    from ..models import M0, M1, M2

    if _meter_like(model) is not None:  # the meters' rates depend on t only as the plant's do
        return time_independent(model.inner, inputs)
    if type(model) not in (M0, M1, M2):
        return False
    if type(inputs) is IdealValveFlow:
        return type(inputs.duty) is DutySchedule
    return type(inputs) in (DutySchedule, MassFlowSchedule, MaxMassFlow)


def _m0_sparsity():
    """The structural pattern of M0's Jacobian (MODEL.md 3) and a colouring with 8 colours.

    Valve k (states i, v, x at 3k..3k+2) depends on its own states and on p_ch (the pressure
    force of a closed valve); the chamber (m_ch, p_ch) on every valve stroke (flow areas),
    m_ch, p_ch, v_pst, x_pst; the piston on p_ch, v_pst, x_pst. Colours: all currents and x_pst;
    all armature velocities and m_ch; each valve stroke; p_ch; v_pst.
    ``tests/test_fastpath.py`` checks the pattern against jacfwd at sampled states.
    """
    from ._rosenbrock import Sparsity

    n = 16
    P = np.zeros((n, n), dtype=bool)
    M, PCH, V, X = 12, 13, 14, 15
    for k in range(4):
        i, v, x = 3 * k, 3 * k + 1, 3 * k + 2
        P[i, [i, v, x]] = True
        P[v, [i, v, x, PCH]] = True
        P[x, v] = True
        P[[M, PCH], x] = True
    P[M, [M, PCH, X]] = True
    P[PCH, [M, PCH, V, X]] = True
    P[V, [PCH, V, X]] = True
    P[X, V] = True
    color = np.zeros(n, dtype=int)
    for k in range(4):
        color[3 * k] = 0
        color[3 * k + 1] = 1
        color[3 * k + 2] = 2 + k
    color[X], color[M], color[PCH], color[V] = 0, 1, 6, 7
    return Sparsity(P, color)


# Plants on which the fixed-step Rosenbrock scheme (``SolverConfig(fixed_steps=N)``) is refused.
# M0: its valve armatures hit the seat and the stroke stop through contact forces smoothed over
# ~1 um (MODEL.md 3, k_c), i.e. the vector field changes its stiffness by orders of magnitude within
# a micrometre; a resting valve sits inside that band. A Rosenbrock step is linearly implicit: it
# freezes df/dz at the start of the step, and once a stage crosses the band that Jacobian is wrong
# by orders of magnitude and the stages amplify instead of damp. With N equal steps over a 5 ms
# control interval (N = 2..16) M0 diverged on almost every interval (scaled errors 1e18..1e77,
# non-finite results) even with all valves off; N = 64 (78 us steps) was still off by 0.8 (scaled)
# on a valve impact, while the adaptive solve needs 80..400 steps per 5 ms there anyway. M2 is
# accurate with N = 2..4 (max scaled error 1.2e-5 / 2.8e-7 on random-duty rollouts,
# bench/results/throughput.md). M1 is allowed but converges only slowly in the piston velocity on
# such rollouts (max scaled error 0.11 at N = 4, 0.01 at N = 32; position 1.7e-3 at N = 4): use it
# only where that was checked against the adaptive solve.
FIXED_STEP_UNSAFE: tuple[str, ...] = ("m0",)


def check_fixed_steps(model, fixed_steps: int) -> None:
    """Raise ValueError if the fixed-step scheme is requested for a plant it is not accurate on."""
    if fixed_steps > 0 and getattr(model, "name", None) in FIXED_STEP_UNSAFE:
        raise ValueError(
            f"SolverConfig.fixed_steps={fixed_steps} is not supported for {model.name.upper()} (its stiff valve "
            f"contacts make fixed Rosenbrock steps diverge); use fixed_steps=0 (adaptive) for "
            f"{sorted(FIXED_STEP_UNSAFE)}"
        )


def _meter_like(model) -> str | None:
    """For a plant with appended meter states (`epcjax.control.loop.Metered`, duck-typed so that
    this module does not import the control package): the inner state whose row of df/dz the
    meters' rows are contained in (their rates are valve flows, like d m_ch/dt); else ``None``."""
    like = getattr(model, "meter_rows_like", None)
    return like if isinstance(like, str) and hasattr(model, "inner") else None


def _with_meters(inner: "Sparsity | None", n_inner: int, like: int, n_meters: int):
    """The pattern of an inner plant plus ``n_meters`` appended states whose rates depend on the
    inner states as row ``like`` does and on nothing appended (dense inner: every column).

    No rate depends on a meter, so the meter columns are zero and take colour 0; each meter row is
    a copy of row ``like``, which a valid colouring of the inner pattern already separates: the
    colouring stays valid and the colour count (the FD Jacobian's evaluations) that of the inner
    plant: on the metered M0 of the env 9 evaluations per FD Jacobian instead of 21, and no df/dt
    (docs/performance.md, "The env's plant step", for what it changes in time).
    """
    from ._rosenbrock import Sparsity

    if inner is None:
        inner = Sparsity(np.ones((n_inner, n_inner), dtype=bool), np.arange(n_inner))
    n = n_inner + n_meters
    P = np.zeros((n, n), dtype=bool)
    P[:n_inner, :n_inner] = inner.pattern
    P[n_inner:, :n_inner] = inner.pattern[like]
    color = np.concatenate([inner.color, np.zeros(n_meters, dtype=inner.color.dtype)])
    return Sparsity(P, color)


def jacobian_sparsity(model):
    """The known `Sparsity` of ``model``'s Jacobian (M0; a metered M0 or M1), or ``None`` (dense)."""
    from ..models import M0

    if type(model) is M0:
        return _m0_sparsity()
    like = _meter_like(model)
    if like is not None:
        inner = model.inner
        n_inner = len(inner.state_names)
        return _with_meters(jacobian_sparsity(inner), n_inner, inner.state_names.index(like),
                            len(model.state_names) - n_inner)  # fmt: skip
    return None

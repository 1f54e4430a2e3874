"""The Rosenbrock fast path of `epcjax.solve`: its exact rewrites of the model
evaluation (`Input.held`, `PlantModel.for_fast_loop`), the M0 Jacobian structure, derivatives and the fixed-step scheme."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epcjax
from epcjax.characteristic import FastPchip, PchipTable
from epcjax.solvers import _controller, _prepare
from epcjax.models.base import PlantModel


def _jit(fn):
    """jax.jit with the compiler options `epcjax.solve` uses on the CPU (half the compile time)."""
    from epcjax.solvers import CPU_COMPILER_OPTIONS

    return jax.jit(fn, compiler_options=CPU_COMPILER_OPTIONS if jax.default_backend() == "cpu" else None)


def test_fast_pchip_is_the_table():
    table = PchipTable.default()
    x = jnp.concatenate([jnp.linspace(-5e-3, 30e-3, 701), table.x_knots])

    def both(F):
        t = PchipTable(table.x_knots, F, scale=1.3)
        f = FastPchip.of(t)
        slope = lambda c: jax.vmap(jax.grad(c.force))(x)  # noqa: E731
        knots = lambda F, cls: jnp.sum(cls(PchipTable(table.x_knots, F, scale=1.3)).force(x[::50]))  # noqa: E731
        g_table = jax.grad(lambda F: knots(F, lambda t: t))(F)
        g_fast = jax.grad(lambda F: knots(F, FastPchip.of))(F)
        return t.force(x), f.force(x), slope(t), slope(f), g_table, g_fast

    a, b, sa, sb, g_table, g_fast = _jit(both)(table.F_knots)
    assert float(jnp.max(jnp.abs(a - b))) < 1e-9
    assert float(jnp.max(jnp.abs(sa - sb))) < 1e-6
    assert np.allclose(g_fast, g_table, rtol=1e-10, atol=1e-10)


def test_fast_pchip_vmapped_over_tables_is_each_table():
    """Per-lane tables (the env's randomised plants) under vmap, against each table alone through
    interpax: the cell lookup must pick each lane's own cell, inside, at the knots and outside."""
    table = PchipTable.default()
    rng = np.random.default_rng(3)
    F = np.asarray(table.F_knots) * rng.uniform(0.8, 1.2, (6, 1)) + rng.normal(0, 50, (6, table.F_knots.shape[0]))
    F = np.sort(F, axis=1)  # monotone tables, as a load characteristic
    x_knots = np.asarray(table.x_knots)[None, :] * rng.uniform(0.9, 1.1, (6, 1))
    xs = np.concatenate([rng.uniform(-3e-3, 26e-3, (6, 40)), x_knots], axis=1)
    fast = jax.jit(jax.vmap(lambda xk, f, x: FastPchip.of(PchipTable(xk, f, scale=1.1)).force(x)))(x_knots, F, xs)
    for lane in range(6):
        ref = PchipTable(x_knots[lane], F[lane], scale=1.1).force(jnp.asarray(xs[lane]))
        np.testing.assert_allclose(np.asarray(fast[lane]), np.asarray(ref), rtol=1e-12, atol=1e-9)


def test_held_input_is_the_schedule():
    sched = epcjax.get_scenario("clutching").duty
    times = jnp.asarray(np.concatenate([np.asarray(sched.t_switch)[:15], np.linspace(0.0, 1.4, 57)]))
    ivf = epcjax.IdealValveFlow(sched)
    m2 = epcjax.make_model("m2")
    y = jnp.asarray([3e5, 0.0, 0.0])

    def both(times):
        held = jax.vmap(lambda t: sched.held(t)(t, None, None))(times)
        flow = jax.vmap(lambda t: jnp.stack([ivf.held(t)(t, y, m2), ivf(t, y, m2)]))(times)
        return held, jax.vmap(sched.value_at)(times), flow

    held, plain, flow = _jit(both)(times)
    assert np.array_equal(np.asarray(held), np.asarray(plain))
    assert np.array_equal(np.asarray(flow[:, 0]), np.asarray(flow[:, 1]))


def _m0_states(n: int = 128, seed: int = 0):
    """M0 states across the smoothing bands (valves at the seat, mid-stroke and past the stop,
    currents zero and not, piston in the friction band and at both stroke limits) and duties."""
    m0 = epcjax.make_model("m0")
    rng = np.random.default_rng(seed)
    scale = np.asarray(m0.state_scale)
    Y = scale * rng.normal(size=(n, 16))
    Y[:, 2:12:3] = np.where(rng.uniform(size=(n, 4)) > 0.5, rng.uniform(-2e-6, 2e-6, (n, 4)),
                            rng.uniform(-2e-4, 1.2e-3, (n, 4)))  # fmt: skip
    Y[:, 0:12:3] = np.abs(Y[:, 0:12:3]) * (rng.uniform(size=(n, 4)) > 0.2)  # currents >= 0, some 0
    Y[:, 12] = np.abs(Y[:, 12]) + 1e-4
    Y[:, 13] = 1e5 + 4 * np.abs(Y[:, 13])
    Y[::3, 14] = rng.uniform(-1e-4, 1e-4, Y[::3].shape[0])  # inside the friction band
    Y[:, 15] = rng.uniform(-2e-3, 0.026, n)  # both piston stroke limits, positive volume
    MD = rng.integers(0, 2, (n, 4)).astype(float)
    return m0, Y, MD


def _assert_valid_colouring(sp):
    for c in range(sp.n_colors):
        assert np.all(sp.pattern[:, sp.color == c].sum(axis=1) <= 1), f"colour {c} shares a row"


def test_m0_jacobian_structure():
    """The hard-coded M0 pattern contains every nonzero of jacfwd at states across the bands,
    and its colouring is valid (columns of one colour touch disjoint rows)."""
    m0, Y, MD = _m0_states()
    sp = m0.jacobian_sparsity()
    _assert_valid_colouring(sp)
    J = _jit(jax.vmap(jax.jacfwd(lambda y, md: m0.vector_field(0.0, y, md))))(jnp.asarray(Y), jnp.asarray(MD))
    outside = np.any(np.asarray(J) != 0, axis=0) & ~sp.pattern
    assert np.all(np.isfinite(np.asarray(J)))
    assert not outside.any(), [(m0.state_names[r], m0.state_names[c]) for r, c in np.argwhere(outside)]


@pytest.mark.parametrize("model", ["m0", "m1"])
def test_metered_plant_jacobian_structure(model):
    """The env's plant (`Metered`: four valve-mass meters appended) gets the inner plant's
    pattern plus the meter rows, with as many colours as the inner plant (the meter columns are
    zero): the pattern contains every nonzero of jacfwd, the colouring is valid, the coloured
    finite-difference Jacobian equals the dense one, and the meters keep the plant autonomous."""
    from epcjax.models import Metered
    from epcjax.solvers._rosenbrock import fd_jacobian as _fd_jacobian
    from epcjax.inputs import DutySchedule

    m0, Y, MD = _m0_states(64, seed=1)
    inner = m0 if model == "m0" else epcjax.make_model("m1")
    if model == "m1":  # M1's states (p_ch, v_pst, x_pst) from M0's samples
        Y = Y[:, [13, 14, 15]]
    met = Metered(inner)
    n_in = len(inner.state_names)
    Y = np.concatenate([Y, 1e-4 * np.random.default_rng(2).uniform(size=(Y.shape[0], 4))], axis=1)
    sp = met.jacobian_sparsity()
    inner_sp = inner.jacobian_sparsity()
    assert sp.pattern.shape == (n_in + 4, n_in + 4)
    assert sp.n_colors == (inner_sp.n_colors if inner_sp is not None else n_in)
    _assert_valid_colouring(sp)
    assert _prepare.time_independent(met, DutySchedule.constant(jnp.zeros(4)), 0.0)

    def jacs(y, md):
        f = lambda t, z: met.vector_field(t, z, md)  # noqa: E731
        return jax.jacfwd(lambda z: f(0.0, z))(y), _fd_jacobian(f, 0.0, y, sp)[1], _fd_jacobian(f, 0.0, y, None)[1]

    J, J_col, J_dense = (np.asarray(a) for a in _jit(jax.vmap(jacs))(jnp.asarray(Y), jnp.asarray(MD)))
    assert np.all(np.isfinite(J))
    outside = np.any(J != 0, axis=0) & ~sp.pattern
    assert not outside.any(), [(met.state_names[r], met.state_names[c]) for r, c in np.argwhere(outside)]
    assert np.any(J[:, n_in:, :n_in] != 0)  # the meters do see the plant (the test can fail)
    # equal up to the rounding of the forward differences (~sqrt(eps) of each row's scale)
    row_scale = np.abs(J_dense).max(axis=2, keepdims=True)
    assert np.all(np.abs(J_col - J_dense) <= 1e-6 * np.abs(J_dense) + 1e-9 * row_scale)


class _Linear(PlantModel):
    """A stiff linear test plant y' = A(lam) y + b u with a closed-form solution."""

    lam: jax.Array = None
    params: None = None
    smoothing: None = None

    name: ClassVar[str] = "linear"
    state_names: ClassVar[tuple[str, ...]] = ("a", "b")
    input_kind: ClassVar[str] = "duty"
    state_scale: ClassVar[np.ndarray] = np.array([1.0, 1.0])

    def vector_field(self, t, y, u):
        k1, k2 = self.lam[0], self.lam[1]
        return jnp.stack([-k1 * y[0] + u[0], k1 * y[0] - k2 * y[1]])


def _linear_exact(lam, t):
    """y(t) from y(0) = (0, 0) with u = 1: a = (1 - e^{-k1 t})/k1, b from the convolution."""
    k1, k2 = lam
    a = (1 - np.exp(-k1 * t)) / k1
    b = (1 - np.exp(-k2 * t)) / k2 - (np.exp(-k2 * t) - np.exp(-k1 * t)) / (k1 - k2)
    return np.stack([a, b], -1)


@pytest.mark.parametrize("solver", ["rodas5p", "ros34pw2"])
def test_derivatives_forward_and_reverse(solver):
    """jacfwd (forward adjoint) and jax.grad (the default checkpointed adjoint) through the
    Rosenbrock solve against the exact sensitivities of a stiff linear plant (k1 = 2000/s).
    The plant's Jacobian depends on lambda: with the W-method ros34pw2 that Jacobian is held
    constant for AD, so this also checks that its derivatives keep their accuracy without
    dJ/dlambda (Rodas5P with J held constant misses it by about 100x; docs/performance.md)."""
    lam0 = jnp.asarray([2000.0, 30.0])
    u = epcjax.DutySchedule.constant([1.0, 0, 0, 0])
    ts = jnp.linspace(0.0, 0.2, 21)

    def traj(lam, adjoint):
        cfg = epcjax.SolverConfig(solver=solver, rtol=1e-9, atol=1e-9, adjoint=adjoint)
        return epcjax.solve(_Linear(lam=lam), u, jnp.zeros(2), 0.2, ts=ts, config=cfg, throw=False).y

    S, y = _jit(jax.jacfwd(lambda lam: (traj(lam, "forward"),) * 2, has_aux=True))(lam0)
    S, y = np.asarray(S), np.asarray(y)
    assert np.allclose(y, _linear_exact(np.asarray(lam0), np.asarray(ts)), rtol=1e-6, atol=1e-9)
    eps = 1e-4
    S_exact = np.stack([(_linear_exact(np.asarray(lam0) * (1 + eps * e), np.asarray(ts))
                         - _linear_exact(np.asarray(lam0) * (1 - eps * e), np.asarray(ts))) / (2 * eps * float(lam0[k]))
                        for k, e in enumerate(np.eye(2))], -1)  # fmt: skip
    assert np.allclose(S, S_exact, rtol=1e-5, atol=1e-9 * np.abs(S_exact).max())
    g = np.asarray(_jit(jax.grad(lambda lam: jnp.sum(traj(lam, "recursive")[:, 1])))(lam0))
    assert np.allclose(g, S[:, 1, :].sum(axis=0), rtol=1e-6)


@pytest.mark.parametrize("solver", [epcjax.Rodas5P, epcjax.ROS34PW2])
def test_rolled_stages_are_the_unrolled_method(solver):
    """The stages as one loop over the tableau's rows (`AbstractRosenbrock.rolled_stages`, the
    forward-mode default) compute the same method as the unrolled stages: on M1 clutching the
    same accepted and rejected steps, the trajectory and its S(t) for two parameters (jacfwd)
    equal to round-off (the two programs sum the stage terms in a different order; any wrong
    coefficient or stage time would move them by the tolerance, 1e-6, or more)."""
    m1 = epcjax.make_model("m1")
    setup = epcjax.get_scenario("clutching").setup("m1")
    names = ("A_pst", "V_d")

    def run(rolled: bool):
        def traj(lam):
            p = epcjax.params.replace(m1.params, **dict(zip(names, lam)))
            cfg = epcjax.SolverConfig(solver=solver(rolled_stages=rolled), adjoint="forward")
            tr = epcjax.solve(eqx.tree_at(lambda m: m.params, m1, p), setup.inputs, setup.y0, 0.3, n_save=31,
                              config=cfg, throw=False)  # fmt: skip
            return tr.y, tr
        lam0 = jnp.asarray([float(epcjax.params.get(m1.params, k)) for k in names])
        S, tr = _jit(jax.jacfwd(traj, has_aux=True))(lam0)
        return np.asarray(S), tr

    (S_r, tr_r), (S_u, tr_u) = run(True), run(False)
    assert int(tr_r.num_accepted) == int(tr_u.num_accepted) > 30 and int(tr_r.num_rejected) == int(tr_u.num_rejected)
    assert np.max(np.abs(np.asarray(tr_r.y - tr_u.y)) / m1.state_scale) < 1e-9
    assert np.max(np.abs(S_r - S_u)) <= 1e-7 * np.max(np.abs(S_u))
    assert np.max(np.abs(S_u)) > 0.0


def test_default_stages_unrolled_when_run_and_rolled_when_differentiated():
    """``rolled_stages=None`` (the default) under the default checkpointed adjoint: a plain M1 solve
    is the unrolled one bit for bit (the fastest run), and ``jax.value_and_grad`` of it is that of
    the rolled one bit for bit (its backward pass compiles in about half the time); the gradient
    agrees with central differences of the plain runs. The rolled and unrolled runs differ in
    their last bits (the stage sums in another order), which lets both equalities fail."""
    m1 = epcjax.make_model("m1")
    setup = epcjax.get_scenario("clutching").setup("m1")
    names = ("A_pst", "V_d")
    lam0 = jnp.asarray([float(epcjax.params.get(m1.params, k)) for k in names])

    def loss(lam, rolled):
        p = epcjax.params.replace(m1.params, **dict(zip(names, lam)))
        cfg = epcjax.SolverConfig(solver=epcjax.Rodas5P(rolled_stages=rolled), rtol=1e-8, atol=1e-8)
        tr = epcjax.solve(eqx.tree_at(lambda m: m.params, m1, p), setup.inputs, setup.y0, 0.3, n_save=31,
                          config=cfg, throw=False)  # fmt: skip
        return jnp.sum(tr.y[:, 1])

    plain = {r: _jit(lambda lam, r=r: loss(lam, r)) for r in (None, False, True)}
    value = {r: float(f(lam0)) for r, f in plain.items()}
    grads = {r: _jit(jax.value_and_grad(lambda lam, r=r: loss(lam, r)))(lam0) for r in (None, True)}
    assert value[False] != value[True]  # the two stage forms part in the last bits
    assert value[None] == value[False]
    assert float(grads[None][0]) == float(grads[True][0]) == value[True]
    np.testing.assert_array_equal(np.asarray(grads[None][1]), np.asarray(grads[True][1]))
    eps = 1e-5
    fd = [(float(plain[None](lam0 * (1 + eps * e))) - float(plain[None](lam0 * (1 - eps * e)))) / (2 * eps * float(lam0[k]))
          for k, e in enumerate(jnp.eye(2))]  # fmt: skip
    np.testing.assert_allclose(np.asarray(grads[None][1]), fd, rtol=1e-4)


@pytest.mark.parametrize("solver, under_grad", [(epcjax.Rodas5P, True), (epcjax.ROS34PW2, False)])
def test_a_gradient_of_a_solve_traces_one_loop(monkeypatch, solver, under_grad):
    """`jax.grad` of `epcjax.solve` traces the fused loop once: with rolled stages for Rodas5P (the
    first gradient's tracing and compile time), unrolled for the W-method ROS34PW2 (its backward
    pass is small, and rolled stages run longer); a plain jitted solve unrolled (for ROS34PW2 the
    same trace as the gradient's: its solve's jit is not traced again). The choice
    is made outside the solve's own jit. Caught: the choice made inside it only (both loops traced
    under the gradient), the W-method rolled."""
    from epcjax.solvers import _fused

    traced, loop = [], _fused.loop
    def spy(*a, **kw):  # the stages the loop runs (None: rolled only under forward-mode AD)
        rolled = kw["solver"].rolled_stages
        traced.append(kw.get("kind") == "lax" if rolled is None else rolled)
        return loop(*a, **kw)

    monkeypatch.setattr(_fused, "loop", spy)
    m1 = epcjax.make_model("m1")
    setup = epcjax.get_scenario("clutching").setup("m1")

    def loss(a):
        p = epcjax.params.replace(m1.params, A_pst=a)
        cfg = epcjax.SolverConfig(solver=solver(), max_steps=4321)  # a static setting of no other test: a fresh trace
        tr = epcjax.solve(eqx.tree_at(lambda m: m.params, m1, p), setup.inputs, setup.y0, 0.02, n_save=5, config=cfg,
                          throw=False)  # fmt: skip
        return jnp.sum(tr.y)

    a0 = float(epcjax.params.get(m1.params, "A_pst"))
    jax.jit(jax.grad(loss)).lower(a0)
    assert traced == [under_grad]
    traced.clear()
    jax.jit(loss).lower(a0)
    assert traced == ([False] if under_grad else [])  # ROS34PW2: the gradient's trace of the solve serves


def _vdp_rhs(t_start, t_stop):
    return lambda t, z: jnp.stack([z[1], 2.0 * (1.0 - z[0] ** 2) * z[1] - z[0] + jnp.sin(t)])


def test_ros34pw2_order_and_dense_output():
    """ROS34PW2 (the W-method, tableau converted from its (alpha, Gamma) form): third order in
    fixed steps on a forced van der Pol oscillator, and its cubic dense output as accurate
    between the steps as the steps themselves (adaptive, against an rtol 1e-12 Rodas5P run)."""
    from epcjax.solvers import _fused as R

    z0, ts = jnp.asarray([2.0, 0.0]), jnp.linspace(0.0, 1.0, 41)
    kw = dict(pcoeff=0.0, icoeff=1.0, max_steps=200_000)
    ref = R.integrate(_vdp_rhs, z0, 0.0, 1.0, ts, None, rtol=1e-12, atol=1e-12, dt0=1e-5, **kw)
    errs = []
    for n in (10, 20, 40, 80):
        r = R.integrate(_vdp_rhs, z0, 0.0, 1.0, ts[-1:], None, rtol=1.0, atol=1.0, dt0=1.0, fixed_steps=n,
                        solver=epcjax.ROS34PW2(), **kw)  # fmt: skip
        errs.append(float(jnp.max(jnp.abs(r.z_final - ref.z_final))))
    order = np.log2(np.asarray(errs[:-1]) / np.asarray(errs[1:]))
    assert np.all((order > 2.7) & (order < 3.3)), order
    for tol in (1e-5, 1e-8):
        r = R.integrate(_vdp_rhs, z0, 0.0, 1.0, ts, None, rtol=tol, atol=tol, dt0=1e-5, solver=epcjax.ROS34PW2(), **kw)
        assert int(r.result) == R.SUCCESS
        err_grid = float(jnp.max(jnp.abs(r.ys - ref.ys)))
        assert err_grid < 3.0 * float(jnp.max(jnp.abs(r.z_final - ref.z_final))) + 10 * tol
        assert err_grid < 100 * tol


def _vdp_mu_loss(mu, kind, checkpoints):
    """sum of x over an output grid of a forced van der Pol run (Rodas5P, rtol 1e-10, ~170 steps)."""
    from epcjax.solvers import _fused as R

    def rhs(t_start, t_stop):
        return lambda t, z: jnp.stack([z[1], mu * (1.0 - z[0] ** 2) * z[1] - z[0] + jnp.sin(t)])

    r = R.integrate(rhs, jnp.asarray([2.0, 0.0]), 0.0, 3.0, jnp.linspace(0.0, 3.0, 31), None, rtol=1e-10, atol=1e-10,
                    dt0=1e-5, pcoeff=0.0, icoeff=1.0, max_steps=3000, kind=kind, checkpoints=checkpoints)  # fmt: skip
    return jnp.sum(r.ys[:, 0])


def test_reverse_replays_the_steps():
    """Reverse mode equals forward mode to rounding when the backward pass recomputes the steps
    from 16 checkpoints (online treeverse; with every step kept, the default, nothing is
    recomputed: test_derivatives_forward_and_reverse). The recomputed steps are compiled differently from the forward pass (last-bit differences);
    without the quantised step sizes of `epcjax.solvers.StepControl.step_bits` (`_controller.quantise`) the replay took other steps
    and this gradient was off by ~1e-5 (M0 clutching: up to 23 %; docs/performance.md)."""
    g_fwd = float(jax.jit(jax.jacfwd(lambda m: _vdp_mu_loss(m, "lax", None)))(5.0))
    g_rev = float(jax.jit(jax.grad(lambda m: _vdp_mu_loss(m, "checkpointed", 16)))(5.0))
    assert abs(g_rev / g_fwd - 1.0) < 1e-11, (g_rev, g_fwd)


def test_vmapped_reverse_mode_with_lanes_finishing_apart():
    """A vmapped reverse-mode gradient through lanes that need different step counts equals the
    sum of the lanes' own gradients. Under vmap a finished lane keeps running the loop body (its
    result discarded); with a zero step there, the select's zero cotangent met infinite
    intermediates and the shared parameter's gradient was NaN (the fused loop now gives such a
    lane a finite trial step)."""
    from epcjax.solvers import _fused as R

    def loss(mu, amp):
        def rhs(t_start, t_stop):
            return lambda t, z: jnp.stack([z[1], mu * (1.0 - z[0] ** 2) * z[1] - z[0] + amp * jnp.sin(t)])

        r = R.integrate(rhs, jnp.asarray([2.0, 0.0]), 0.0, 2.0, jnp.linspace(0.0, 2.0, 5), None, rtol=1e-8, atol=1e-8,
                        dt0=1e-5, pcoeff=0.0, icoeff=1.0, max_steps=2000, kind="checkpointed")  # fmt: skip
        return jnp.sum(r.ys[:, 0]), r.num_steps

    amps = jnp.asarray([0.0, 3.0])
    grad_one = _jit(jax.grad(lambda m, a: loss(m, a)[0]))  # unbatched: one lane per call
    g_one = np.asarray([float(grad_one(5.0, a)) for a in amps])
    g_all = _jit(jax.grad(lambda m: jnp.sum(jax.vmap(lambda a: loss(m, a)[0])(amps))))(5.0)
    steps = _jit(jax.vmap(lambda a: loss(5.0, a)[1]))(amps)
    assert int(steps[0]) != int(steps[1])  # the lanes finish at different iterations
    assert np.all(np.isfinite(g_one)) and np.isfinite(float(g_all))
    assert abs(float(g_all) / float(np.sum(g_one)) - 1.0) < 1e-10


def test_quantised_step_sizes():
    """`_quantise` rounds down to H_BITS significant bits, idempotent and within 2^(1-H_BITS)."""
    from epcjax.solvers import _fused as R

    h = jnp.asarray(np.random.default_rng(0).uniform(1e-9, 1e-2, 1000))
    H_BITS = epcjax.solvers.StepControl().step_bits
    q = _controller.quantise(h, H_BITS)
    assert np.all(q <= h) and np.all(q > h * (1 - 2.0 ** (1 - H_BITS)))
    assert np.array_equal(np.asarray(_controller.quantise(q, H_BITS)), np.asarray(q))
    m, _ = np.frexp(np.asarray(q))
    assert np.all(m * 2**H_BITS == np.floor(m * 2**H_BITS))


def test_bad_checkpoints_rejected():
    for bad in (0, -3, True, 2.5):
        with pytest.raises(ValueError, match="checkpoints must be None or an integer >= 1"):
            epcjax.SolverConfig(checkpoints=bad)


def test_fixed_steps_match_adaptive_on_a_control_interval():
    m2 = epcjax.make_model("m2")
    y = jnp.asarray([3.2e5, 0.01, 8e-3])
    u = epcjax.DutySchedule.constant([0, 0, 1, 0])
    ref = epcjax.solve(m2, u, y, 0.205, t0=0.2, n_save=2, config=epcjax.SolverConfig(solver="rodas5p", rtol=1e-11,
                                                                                       atol=1e-11))  # fmt: skip
    tr = epcjax.solve(m2, u, y, 0.205, t0=0.2, n_save=2, config=epcjax.SolverConfig(solver="rodas5p", fixed_steps=4))
    assert int(tr.num_steps) == 4
    assert np.all(np.abs(np.asarray((tr.y_final - ref.y_final) / m2.state_scale)) < 1e-5)


def test_rosenbrock_reports_failure_like_diffrax():
    cfg = epcjax.SolverConfig(solver="rodas5p", max_steps=20)
    tr = epcjax.simulate(epcjax.make_model("m2"), "clutching", n_save=11, config=cfg, throw=False)
    assert int(tr.result_code) == 1 and int(tr.num_steps) == 20 and 0 < float(tr.t_reached) < 1.4
    assert np.all(np.isinf(np.asarray(tr.y)[-1]))
    with pytest.raises(epcjax.SolveError, match="maximum number of solver steps"):
        epcjax.simulate(epcjax.make_model("m2"), "clutching", n_save=11, config=cfg)


def test_bad_fixed_steps_rejected():
    with pytest.raises(ValueError, match="fixed_steps"):
        epcjax.SolverConfig(solver="kvaerno5", fixed_steps=4)
    with pytest.raises(ValueError, match="fixed_steps"):
        epcjax.SolverConfig(solver="rodas5p", fixed_steps=-1)
    # M0: fixed Rosenbrock steps diverge on its valve contacts (M0.fixed_steps_safe is False)
    setup = epcjax.get_scenario("clutching").setup("m0")
    with pytest.raises(ValueError, match="fixed_steps=4 is not supported for M0"):
        epcjax.solve(epcjax.make_model("m0"), setup.inputs, setup.y0, 0.005, n_save=2,
                     config=epcjax.SolverConfig(fixed_steps=4))  # fmt: skip


class _Gain(eqx.Module):
    k: jax.Array


def _double(m, x):
    return m.k * x


def _with_options(fj) -> bool:
    return any(key[1] is not None for key in fj._jitted)


def test_solve_compiler_options_per_path():
    """The Rosenbrock fast path compiles with XLA's defaults, the diffrax paths with the
    elemental emitters (`epcjax.solvers.solve_options`)."""
    import importlib

    solve_mod = importlib.import_module("epcjax.solvers")
    args = (None, None, None, 0.0, 1.0, None)
    assert solve_mod.solve_options(*args, epcjax.SolverConfig(), False) == {}
    for cfg, progress in ((epcjax.SolverConfig(solver="kvaerno5"), False), (epcjax.SolverConfig(), True),
                          (epcjax.SolverConfig(adjoint="direct"), False)):  # fmt: skip
        assert solve_mod.solve_options(*args, cfg, progress) == solve_mod.CPU_COMPILER_OPTIONS
    assert solve_mod.solve_options(*args, epcjax.SolverConfig(), False, object()) == solve_mod.CPU_COMPILER_OPTIONS


def test_filter_jit_compiler_options_fail_safe(monkeypatch):
    """`epcjax.solvers.FilterJit` (compiler options through the private jax._src.core
    trace_state_clean) gives the right result on every path: top level with options, nested in a
    jit/vmap, without the private function, with that function misreporting a nested call as top
    level, and with an option XLA does not know."""
    import importlib

    jit_mod = importlib.import_module("epcjax.solvers._jit")
    FilterJit = jit_mod.FilterJit

    assert FilterJit._top_level()  # the private function exists in this JAX
    m, x = _Gain(jnp.asarray(3.0)), jnp.arange(4.0)
    f = FilterJit(_double)
    assert np.array_equal(f(m, x), 3.0 * x) and not f.options_disabled
    assert _with_options(f)  # the options jit was used at the top level
    assert np.array_equal(jax.jit(lambda k: f(_Gain(k), x))(2.0), 2.0 * x)
    assert np.array_equal(jax.vmap(lambda k: f(_Gain(k), x))(jnp.ones(2)), np.ones((2, 1)) * x)

    monkeypatch.setattr(jit_mod, "TRACE_STATE_CLEAN", ("jax._src.core", "no_such_function"))
    g = FilterJit(_double)  # the private API gone: no options, same result
    assert np.array_equal(g(m, x), 3.0 * x) and not _with_options(g)
    monkeypatch.undo()

    monkeypatch.setattr(FilterJit, "_top_level", staticmethod(lambda: True))  # nested seen as top level
    h = FilterJit(_double)
    assert np.array_equal(jax.jit(lambda k: h(_Gain(k), x))(2.0), 2.0 * x) and h.options_disabled
    monkeypatch.undo()

    bad = FilterJit(_double, options={"xla_option_that_does_not_exist": True})
    assert np.array_equal(bad(m, x), 3.0 * x) and bad.options_disabled
    with pytest.raises(TypeError):  # errors of the function itself are not swallowed
        FilterJit(lambda m, x: m.k * x + "a")(m, x)


def _decays(seed: int, n_samples: int, max_steps: int, n_slots: int):
    """37 decays dz/dt = -lam z (lam from 1 to 1e4 per second, so from a handful to hundreds of
    steps) over horizons of their own, on the work queue of ``n_slots`` lanes and as vmapped
    `integrate` loops: (problems, queued, plain)."""
    from epcjax.solvers import _fused

    n = 37
    rng = np.random.default_rng(seed)
    problems = dict(lam=jnp.asarray(rng.permutation(np.geomspace(1.0, 1e4, n))), t1=jnp.linspace(0.5, 2.0, n))
    problems["ts"] = problems["t1"][:, None] * jnp.linspace(0.0, 1.0, n_samples)
    kw = dict(rtol=1e-8, atol=1e-10, dt0=1e-4, pcoeff=0.0, icoeff=1.0, max_steps=max_steps, autonomous=True)

    def args(p):
        return (lambda t0, t1: lambda t, z: -p["lam"] * z), jnp.array([1.0, 2.0]), 0.0, p["t1"], p["ts"], None

    queued = jax.jit(lambda ps: _fused.integrate_queue(lambda p: _fused.loop(*args(p), **kw), ps, n_slots))(problems)
    plain = jax.jit(jax.vmap(lambda p: _fused.integrate(*args(p), **kw)))(problems)
    return problems, queued, plain


@pytest.mark.parametrize("n_slots", [5, 24])
def test_the_work_queue_runs_each_problem_as_its_own_loop(n_slots):
    """`_fused.integrate_queue` (`_decays`) on 5 or 24 lanes that take the next problem when theirs
    is done (1 or 3 lanes collected per iteration, so lanes that end together wait their turn):
    every problem takes exactly the steps of its own `integrate` loop (vmapped), its samples are
    that loop's (to rounding: the lanes are vectorised apart) and the closed form to the tolerance."""
    problems, queued, plain = _decays(3, 11, 4096, n_slots)
    steps = np.asarray(plain.num_steps)
    assert steps.max() > 5 * steps.min()  # the problems take very different step counts
    np.testing.assert_array_equal(np.asarray(queued.num_steps), steps)
    np.testing.assert_array_equal(np.asarray(queued.result), np.zeros(steps.shape[0], int))
    np.testing.assert_allclose(np.asarray(queued.ys), np.asarray(plain.ys), rtol=1e-9, atol=1e-12)  # lane widths round apart
    exact = np.exp(-np.asarray(problems["lam"])[:, None] * np.asarray(problems["ts"]))[:, :, None] * np.array([1.0, 2.0])
    np.testing.assert_allclose(np.asarray(queued.ys), exact, rtol=1e-5, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(queued.t_final), np.asarray(problems["t1"]))


def test_the_work_queue_marks_what_a_failed_problem_did_not_reach():
    """The queue's lanes keep their output buffers from problem to problem: a problem that runs out
    of steps (60 here; the stiff decays need hundreds) must still read inf at the samples it did not
    reach, as its own loop does, not the samples of the lane's previous problem."""
    _, queued, plain = _decays(4, 201, 60, 5)
    failed = np.asarray(plain.result) != 0
    assert 3 <= failed.sum() <= failed.shape[0] - 3  # some problems fail, some do not
    assert np.isinf(np.asarray(plain.ys)[failed]).any(axis=(1, 2)).all()  # each failure leaves samples unreached
    np.testing.assert_array_equal(np.asarray(queued.result), np.asarray(plain.result))
    np.testing.assert_array_equal(np.asarray(queued.num_steps), np.asarray(plain.num_steps))
    np.testing.assert_array_equal(np.isinf(np.asarray(queued.ys)), np.isinf(np.asarray(plain.ys)))
    np.testing.assert_allclose(np.asarray(queued.ys), np.asarray(plain.ys), rtol=1e-8, atol=1e-12)  # lane widths round apart

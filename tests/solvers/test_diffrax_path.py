"""The Rosenbrock methods as diffrax solvers: `diffrax.diffeqsolve` with `epcjax.Rodas5P` against
the fused loop, dense output, events, failures as `RESULTS` and `throw` under jit."""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import epcjax
from epcjax.solvers import QuantisedPIDController, StepControl

WIDE = StepControl(save_window=64)  # no save-window cap in the fused loop: the same steps as diffeqsolve


@pytest.mark.parametrize("name,t1", [("m2", 0.3), ("m1", 0.3), ("m0", 0.1)])
def test_diffeqsolve_path_takes_the_fused_loops_steps(name, t1):
    """The same method and controller in both loops: identical step sequences (accepted and
    rejected counts), and trajectories that agree to the round-off floor of the solve itself.

    The floor is measured, not assumed: the fused loop run again from initial states one ulp
    away (each nonzero component, up and down) moves by as much as the two loops differ, because
    the two loops are different compiled programs whose results differ in the last bits from the
    first step on, and the solve amplifies any last-bit difference by the same factor (measured,
    rtol = atol = 1e-6, clutching: M2 3.0e-10 / 8.6e-10 for one ulp of p_ch, the loops 4.3e-10;
    M1 1.2e-10 / 1.7e-10, the loops 1.5e-10; M0 0.97e-10 to 1.7e-10, the loops 1.0e-10). A
    different input, stage time or step in either loop would differ by orders of magnitude more."""
    m = epcjax.make_model(name)
    setup = epcjax.get_scenario("clutching").setup(name)

    def run(y0, config):
        return epcjax.solve(m, setup.inputs, y0, t1, t0=setup.t0, n_save=41, config=config)

    fused_cfg = epcjax.SolverConfig(step_control=WIDE)
    fused = run(setup.y0, fused_cfg)
    other = run(setup.y0, epcjax.SolverConfig(step_control=WIDE, adjoint="direct"))  # the direct adjoint is diffrax's
    assert (fused.path, other.path) == ("fused", "diffeqsolve")
    assert int(fused.num_accepted) == int(other.num_accepted) and int(fused.num_rejected) == int(other.num_rejected)
    assert int(fused.num_steps) > 50  # a real solve, not a few steps

    floor = round_off_floor(lambda y0: run(y0, fused_cfg).y, setup.y0, fused.y, m.state_scale)
    err = float(np.max(np.abs(np.asarray(fused.y - other.y)) / m.state_scale))
    assert 0.0 < floor < 1e-9, floor  # a real round-off floor, far below the tolerance
    assert err <= 2.0 * floor, (err, floor)


def round_off_floor(run, y0, base, scale) -> float:
    """How far the solve ``run(y0) -> ys`` moves when one nonzero component of ``y0`` moves by one
    ulp (up and down, the largest scaled max difference against ``base``): the round-off floor
    of two differently compiled programs of the same solve."""
    y0 = np.asarray(y0, dtype=float)
    floor = 0.0
    for i in np.flatnonzero(y0):
        for direction in (np.inf, -np.inf):
            nudged = y0.copy()
            nudged[i] = np.nextafter(nudged[i], direction)
            floor = max(floor, float(np.max(np.abs(np.asarray(run(jnp.asarray(nudged)) - base)) / scale)))
    return floor


def _m2_setup():
    m2 = epcjax.make_model("m2")
    setup = epcjax.get_scenario("clutching").setup("m2")
    scale = jnp.asarray(m2.state_scale)
    sched = epcjax.IdealValveFlow(setup.inputs) if isinstance(setup.inputs, epcjax.DutySchedule) else setup.inputs

    def f(t, z, args):
        y = z * scale
        return m2.vector_field(t, y, sched(t, y, m2)) / scale

    jumps = sched.jump_times()
    return m2, setup, sched, scale, f, jumps


def test_dense_output_is_the_fused_loops():
    """``SaveAt(dense=True)`` of a diffeqsolve with Rodas5P, evaluated at 301 times, equals the
    fused loop's outputs there (both from the Rosenbrock dense output on the same steps), to
    the round-off floor of the solve (`round_off_floor`)."""
    m2, setup, sched, scale, f, jumps = _m2_setup()
    t1 = 0.3
    ts = jnp.linspace(setup.t0, t1, 301)
    ctrl = QuantisedPIDController(rtol=1e-6, atol=1e-6, jump_ts=jumps, control=StepControl(save_window=512))
    sol = diffrax.diffeqsolve(diffrax.ODETerm(f), epcjax.Rodas5P(autonomous=True), setup.t0, t1, 1e-6,
                              jnp.asarray(setup.y0) / scale, saveat=diffrax.SaveAt(dense=True),
                              stepsize_controller=ctrl, max_steps=100_000)  # fmt: skip
    dense = jax.vmap(sol.evaluate)(ts) * scale
    cfg = epcjax.SolverConfig(step_control=StepControl(save_window=512))

    def fused(y0):
        return epcjax.solve(m2, setup.inputs, y0, t1, t0=setup.t0, ts=ts, config=cfg)

    ref = fused(setup.y0)
    assert int(sol.stats["num_accepted_steps"]) == int(ref.num_accepted)
    err = np.max(np.abs(np.asarray(dense - ref.y) / m2.state_scale))
    floor = round_off_floor(lambda y0: fused(y0).y, setup.y0, ref.y, m2.state_scale)
    assert 0.0 < floor < 1e-8, floor
    assert err <= 2.0 * floor, (err, floor)
    # and the dense output is an interpolant, not the nodes only: mid-step values differ from
    # linear interpolation of the saved nodes by more than the tolerance on this solve
    lin = np.interp(np.asarray(ts), np.asarray(ts[::10]), np.asarray(ref.y[::10, 2]))
    assert np.max(np.abs(lin - np.asarray(dense[:, 2]))) > 1e-6


def test_event_on_rodas5p_in_diffeqsolve():
    """A terminating event (the piston reaching 5 mm) on a Rodas5P diffeqsolve: the event time
    equals the crossing of the fused loop's solution, found independently by bisection on its
    dense samples (1e-7 s), and the state there is on the surface."""
    m2, setup, sched, scale, f, jumps = _m2_setup()
    X = 5e-3
    event = diffrax.Event(lambda t, y, args, **kw: y[2] * scale[2] - X, root_finder=optx.Newton(rtol=1e-12, atol=1e-12))
    ctrl = diffrax.ClipStepSizeController(diffrax.PIDController(rtol=1e-8, atol=1e-8), jump_ts=jumps)
    sol = diffrax.diffeqsolve(diffrax.ODETerm(f), epcjax.Rodas5P(), setup.t0, 0.6, 1e-6, jnp.asarray(setup.y0) / scale,
                              stepsize_controller=ctrl, event=event, max_steps=100_000)  # fmt: skip
    assert sol.result == diffrax.RESULTS.event_occurred
    t_event = float(sol.ts[-1])
    ts = jnp.linspace(setup.t0, 0.6, 6001)
    ref = epcjax.solve(m2, setup.inputs, setup.y0, 0.6, t0=setup.t0, ts=ts,
                       config=epcjax.SolverConfig(rtol=1e-8, atol=1e-8))  # fmt: skip
    x = np.asarray(ref.state("x_pst"))
    k = int(np.argmax(x >= X))
    assert x[k] >= X and k > 0, "the piston must reach 5 mm in the reference"
    t_cross = float(ts[k - 1]) + (X - x[k - 1]) / (x[k] - x[k - 1]) * float(ts[k] - ts[k - 1])
    assert abs(t_event - t_cross) < 1e-6, (t_event, t_cross)
    assert abs(float(sol.ys[-1][2] * scale[2]) - X) < 1e-9


def test_failures_are_results_and_throw_works_under_jit():
    """A solve out of steps reports `RESULTS.max_steps_reached` (an enumeration, vmappable), and
    ``throw=True`` raises under ``jit`` and ``vmap`` through `equinox.error_if`."""
    m2 = epcjax.make_model("m2")
    setup = epcjax.get_scenario("clutching").setup("m2")
    cfg = epcjax.SolverConfig(max_steps=20)
    tr = epcjax.solve(m2, setup.inputs, setup.y0, 0.3, n_save=11, config=cfg, throw=False)
    assert tr.result == epcjax.RESULTS.max_steps_reached and int(tr.result_code) == 1
    assert epcjax.RESULTS[tr.result].startswith("The maximum number of solver steps")

    def run(y0, t1):  # t1 traced: one compilation for the failing and the succeeding solve
        return epcjax.solve(m2, setup.inputs, y0, t1, n_save=11, config=cfg, throw=True).y

    y0 = jnp.asarray(setup.y0)
    throwing = jax.jit(run)
    assert np.all(np.isfinite(np.asarray(throwing(y0, 1e-5))))  # 20 steps suffice: no error
    with pytest.raises(Exception, match="M2 solve failed"):
        jax.block_until_ready(throwing(y0, 0.3))
    with pytest.raises(Exception, match="M2 solve failed"):
        jax.block_until_ready(jax.vmap(run, in_axes=(None, 0))(y0, jnp.asarray([1e-5, 0.3])))


def test_solver_objects_and_names():
    """A solver is an object (strings only as names for the edges); bad ones are refused by name."""
    assert isinstance(epcjax.SolverConfig().solver, epcjax.Rodas5P)
    assert isinstance(epcjax.SolverConfig(solver="ros34pw2").solver, epcjax.ROS34PW2)
    assert epcjax.SolverConfig(solver=epcjax.Rodas4()).solver_name == "rodas4"
    assert epcjax.SolverConfig(solver=diffrax.Kvaerno5()).solver_name == "kvaerno5"
    with pytest.raises(ValueError, match="solver must be one of .* got 'rodas9'"):
        epcjax.SolverConfig(solver="rodas9")
    with pytest.raises(TypeError, match="diffrax.AbstractSolver"):
        epcjax.SolverConfig(solver=42)
    with pytest.raises(ValueError, match="linear_solver must be one of"):
        epcjax.Rodas5P(linear_solver="qr")
    assert epcjax.Rodas5P().order(None) == 5 and epcjax.Rodas5P().error_order(None) == 5.0
    assert epcjax.ROS34PW2().order(None) == 3 and epcjax.Rodas4().order(None) == 4
    # the solver is a static field: a name and the object must give equal, equally hashed solvers
    # (one jit cache entry for both)
    by_name, by_object = epcjax.SolverConfig(solver="rodas5p").solver, epcjax.SolverConfig(solver=epcjax.Rodas5P()).solver
    assert by_name == by_object and hash(by_name) == hash(by_object)

"""The one place diffrax is configured: solver, root finder, step control, tolerances, errors.

``solve(model, inputs, y0, t1)`` integrates any plant model under any input and returns a
`Trajectory` on an output grid. Design points:

* **State scaling.** The solver works on ``z = y / model.state_scale`` (pressures ~1e5 Pa,
  strokes ~1e-3 m, currents ~1 A), so one ``rtol``/``atol`` pair means the same for every state
  (``atol`` is in units of each state's scale: ``atol=1e-6`` is 0.1 Pa on p_ch and 1 nm on a
  valve stroke) and the Newton matrices of the implicit solvers are well conditioned.
* **Jump times.** The input's switching instants go to `diffrax.ClipStepSizeController` as
  ``jump_ts``: no step straddles a switch.
* **Failure is reported.** The solve never throws inside ``jit``; the returned trajectory
  carries diffrax's result code, the time reached and the step counts, and `Trajectory.check`
  (called by `solve` unless ``throw=False``) raises `SolveError` naming the model, the scenario,
  the diffrax result and the time reached.
* **No recompilation** for new parameter values, initial states, input schedules of the same
  shape, horizons or tolerances: they are all traced leaves; only the model class, the
  smoothing mode (hard or smooth), the solver choice and the output-grid length are static.
"""

from __future__ import annotations

import dataclasses
import importlib

import equinox as eqx
import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from . import _hotpath, _rosenbrock
from ._validate import is_concrete
from .inputs import Input, adapt_to_model
from .models.base import PlantModel

IMPLICIT = {"kvaerno3": diffrax.Kvaerno3, "kvaerno4": diffrax.Kvaerno4, "kvaerno5": diffrax.Kvaerno5}
EXPLICIT = {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "dopri8": diffrax.Dopri8}
# Linearly implicit methods of `epcjax._rosenbrock` (one Jacobian per step, own loop; no root finder).
ROSENBROCK = dict(_rosenbrock.TABLEAUS)
SOLVERS = {**IMPLICIT, **EXPLICIT, **ROSENBROCK}
ROOT_FINDERS = ("newton", "chord", "verychord")
ADJOINTS = ("recursive", "forward", "direct")


def _leaf(default):
    return eqx.field(converter=lambda v: jnp.asarray(v, dtype=float), default=default)


class SolverConfig(eqx.Module):
    """How to solve.

    Attributes:
        solver: one of `SOLVERS` (static): the implicit Kvaerno methods, the explicit Tsit5/Dopri
            (non-stiff M2), or the Rosenbrock methods ``"rodas5p"``/``"rodas4"`` (stiff M0/M1: one
            Jacobian per step, `epcjax._rosenbrock`; ``root_finder`` does not apply to them) and
            the W-method ``"ros34pw2"`` (order 3; its Jacobian is held constant for AD, exact for a
            W-method: on M0 clutching at 2e-6, S(t) 0.63 s against Rodas5P's 1.86 s, a reverse
            gradient 0.80 s against 0.88 s, a 1.9x slower plain solve; docs/performance.md).
        root_finder: ``"newton"`` (optimistix.Newton, re-linearised every iteration),
            ``"chord"`` (one Jacobian per step) or ``"verychord"`` (diffrax's default) (static).
        rtol, atol: step-control tolerances; ``atol`` in units of the model's state scale.
        pcoeff, icoeff: PID step-size controller coefficients.
        dt0: first step [s].
        max_steps: step budget (static), sized for the longest scenario.
        adjoint: ``"recursive"`` (reverse mode, checkpointed; the default), ``"forward"``
            (`diffrax.ForwardMode`, needed by ``jax.jacfwd``/``jvp``) or ``"direct"`` (static).
        fixed_steps: 0 (adaptive, the default) or N > 0: N equal steps of a Rosenbrock
            ``solver`` over [t0, t1], no error control (static). For short intervals with a
            constant input, e.g. the 5 ms control steps of a sampled-data loop or an env on M2;
            ``bench/throughput.py`` checks its error against the adaptive solve (M1: slow
            convergence in v_pst, see docs/performance.md). Refused (ValueError) for M0, where
            fixed Rosenbrock steps diverge (`epcjax._hotpath.FIXED_STEP_UNSAFE`).
        checkpoints: reverse mode (``adjoint="recursive"``) only: how many step states the
            backward pass keeps (static). ``None`` (the default): on the Rosenbrock path every
            step's (``max_steps`` slots, allocated only under reverse-mode AD: about
            ``max_steps * (n + 4) * 8`` bytes per solve, 15.6 MB for M0 at 100_000 steps), so no
            step is recomputed (M0 clutching, ros34pw2: a reverse gradient 3.9x a solve, against
            9.7x with equinox's default of ``sqrt(2 max_steps)`` checkpoints; docs/performance.md); on the
            diffrax paths diffrax's default. An int bounds the memory of vmapped reverse-mode
            solves: the backward pass then recomputes steps from the checkpoints (online
            treeverse), with the same result (the step sizes are quantised so that a replay takes
            the forward pass's steps, `epcjax._rosenbrock._quantise`).
    """

    solver: str = eqx.field(static=True, default="rodas5p")
    root_finder: str = eqx.field(static=True, default="newton")
    rtol: Float[Array, ""] = _leaf(1e-6)
    atol: Float[Array, ""] = _leaf(1e-6)
    pcoeff: Float[Array, ""] = _leaf(0.0)
    icoeff: Float[Array, ""] = _leaf(1.0)
    dt0: Float[Array, ""] = _leaf(1e-6)
    max_steps: int = eqx.field(static=True, default=100_000)
    adjoint: str = eqx.field(static=True, default="recursive")
    fixed_steps: int = eqx.field(static=True, default=0)
    checkpoints: int | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {sorted(SOLVERS)}, got {self.solver!r}")
        if self.root_finder not in ROOT_FINDERS:
            raise ValueError(f"root_finder must be one of {ROOT_FINDERS}, got {self.root_finder!r}")
        if self.adjoint not in ADJOINTS:
            raise ValueError(f"adjoint must be one of {ADJOINTS}, got {self.adjoint!r}")
        if is_concrete((self.rtol, self.atol, self.dt0)):
            for name in ("rtol", "atol", "dt0"):
                v = float(getattr(self, name))
                if not (np.isfinite(v) and v > 0):
                    raise ValueError(f"SolverConfig.{name} must be > 0, got {v}")
        if not self.max_steps > 0:
            raise ValueError(f"SolverConfig.max_steps must be > 0, got {self.max_steps}")
        if self.fixed_steps < 0 or (self.fixed_steps > 0 and self.solver not in ROSENBROCK):
            raise ValueError(f"SolverConfig.fixed_steps must be 0 or, with a Rosenbrock solver {sorted(ROSENBROCK)}, "
                             f"> 0; got {self.fixed_steps} with {self.solver!r}")  # fmt: skip
        if self.checkpoints is not None and (isinstance(self.checkpoints, bool) or not isinstance(self.checkpoints, (int, np.integer)) or self.checkpoints < 1):
            raise ValueError(f"SolverConfig.checkpoints must be None or an integer >= 1, got {self.checkpoints!r}")


class SolveError(RuntimeError):
    """A solve did not reach its end time (carries the diffrax result and where it stopped)."""


def result_message(code: int) -> str:
    return diffrax.RESULTS._index_to_message[int(code)] or "success"


class Trajectory(eqx.Module):
    """A solution on its output grid.

    Attributes:
        t: output times [s], shape (n_t,).
        y: states, shape (n_t, n_states), columns named by ``state_names`` (SI units).
        y_final: the state where the solve stopped.
        result_code: diffrax result (0 = success); t_reached: where the solve stopped [s].
        num_steps, num_accepted, num_rejected: solver step counts.
    """

    t: Float[Array, " n_t"]
    y: Float[Array, "n_t n_states"]
    y_final: Float[Array, " n_states"]
    result_code: Array
    t_reached: Array
    num_steps: Array
    num_accepted: Array
    num_rejected: Array
    model_name: str = eqx.field(static=True)
    state_names: tuple[str, ...] = eqx.field(static=True)

    def state(self, name: str) -> Array:
        """The column of state ``name`` (e.g. ``"p_ch"``)."""
        try:
            k = self.state_names.index(name)
        except ValueError:
            raise KeyError(f"{self.model_name} has no state {name!r}; states: {self.state_names}") from None
        return self.y[..., k]

    @property
    def ok(self) -> bool:
        return bool(np.all(np.asarray(self.result_code) == 0))

    def check(self, scenario: str | None = None) -> "Trajectory":
        """Raise `SolveError` unless the solve succeeded; return ``self``."""
        if not is_concrete(self.result_code):
            return self
        codes = np.atleast_1d(np.asarray(self.result_code))
        if np.all(codes == 0):
            return self
        k = int(np.argmax(codes != 0))
        t_reached = np.atleast_1d(np.asarray(self.t_reached))[k]
        t_end = np.atleast_2d(np.asarray(self.t))[min(k, np.atleast_2d(np.asarray(self.t)).shape[0] - 1), -1]
        steps = np.atleast_1d(np.asarray(self.num_steps))[k]
        where = f" (batch member {k})" if codes.size > 1 else ""
        raise SolveError(
            f"{self.model_name.upper()} solve failed{where} on scenario "
            f"{scenario if scenario else '<custom>'}: diffrax result {int(codes[k])} "
            f"({result_message(codes[k]).splitlines()[0]}) at t = {float(t_reached):.6g} s of "
            f"{float(t_end):.6g} s, after {int(steps)} steps"
        )


def _rhs(t, z, args):
    model, inputs, scale = args
    y = z * scale
    return model.vector_field(t, y, inputs(t, y, model)) / scale


def _make_solver(config: SolverConfig):
    cls = SOLVERS[config.solver]
    if config.solver not in IMPLICIT:
        return cls()
    if config.root_finder == "newton":
        root = optx.Newton(rtol=config.rtol, atol=config.atol)
    elif config.root_finder == "chord":
        root = optx.Chord(rtol=config.rtol, atol=config.atol)
    else:
        root = diffrax.VeryChord(rtol=config.rtol, atol=config.atol)
    return cls(root_finder=root)


def _make_adjoint(config: SolverConfig):
    return {
        "recursive": diffrax.RecursiveCheckpointAdjoint(checkpoints=config.checkpoints),
        "forward": diffrax.ForwardMode(),
        "direct": diffrax.DirectAdjoint(),
    }[config.adjoint]


def _solve_rosenbrock(model, inputs, y0, t0, t1, ts, config: SolverConfig) -> Trajectory:
    """The Rosenbrock fast path (`epcjax._rosenbrock`), on the scaled state like the diffrax path."""
    _hotpath.check_fixed_steps(model, config.fixed_steps)
    scale = jnp.asarray(model.state_scale, dtype=float)
    fast = _hotpath.prepare_model(model)

    def step_rhs(t_start, t_stop):
        held = _hotpath.hold(inputs, t_start)
        inp = inputs if held is None else held

        def f(t, z):
            y = z * scale
            return fast.vector_field(t, y, inp(t, y, fast)) / scale

        return f

    res = _rosenbrock.integrate(
        step_rhs, y0 / scale, t0, t1, ts, inputs.jump_times(),
        rtol=config.rtol, atol=config.atol, dt0=config.dt0, pcoeff=config.pcoeff, icoeff=config.icoeff,
        max_steps=config.max_steps, kind="lax" if config.adjoint == "forward" else "checkpointed",
        tableau=ROSENBROCK[config.solver], autonomous=_hotpath.time_independent(model, inputs),
        fixed_steps=config.fixed_steps, sparsity=_hotpath.jacobian_sparsity(model), checkpoints=config.checkpoints,
    )  # fmt: skip
    return Trajectory(
        t=ts,
        y=res.ys * scale,
        y_final=res.z_final * scale,
        result_code=res.result,
        t_reached=res.t_final,
        num_steps=res.num_steps,
        num_accepted=res.num_accepted,
        num_rejected=res.num_rejected,
        model_name=model.name,
        state_names=model.state_names,
    )


def _solve_impl(model, inputs, y0, t0, t1, ts, config: SolverConfig, progress: bool, event=None):
    if config.solver in ROSENBROCK:
        if event is None and not progress and config.adjoint != "direct":
            return _solve_rosenbrock(model, inputs, y0, t0, t1, ts, config)
        # events (the hard-mode phases of epcjax.hybrid), progress bars and the direct adjoint
        # are diffrax's: use its Kvaerno5 + Newton at the same tolerances there
        config = dataclasses.replace(config, solver="kvaerno5", root_finder="newton", fixed_steps=0)
    scale = jnp.asarray(model.state_scale, dtype=float)
    controller = diffrax.PIDController(
        rtol=config.rtol, atol=config.atol, pcoeff=config.pcoeff, icoeff=config.icoeff
    )
    jumps = inputs.jump_times()
    if jumps is not None and jumps.shape[-1] > 0:
        controller = diffrax.ClipStepSizeController(controller, jump_ts=jumps)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_rhs),
        _make_solver(config),
        t0,
        t1,
        config.dt0,
        y0 / scale,
        args=(model, inputs, scale),
        saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(t1=True)]),
        stepsize_controller=controller,
        max_steps=config.max_steps,
        throw=False,
        adjoint=_make_adjoint(config),
        progress_meter=diffrax.TqdmProgressMeter() if progress else diffrax.NoProgressMeter(),
        event=event,
    )
    ys, y_last = sol.ys
    _, t_last = sol.ts
    return Trajectory(
        t=ts,
        y=ys * scale,
        y_final=y_last[-1] * scale,
        result_code=sol.result._value,
        t_reached=t_last[-1],
        num_steps=sol.stats["num_steps"],
        num_accepted=sol.stats["num_accepted_steps"],
        num_rejected=sol.stats["num_rejected_steps"],
        model_name=model.name,
        state_names=model.state_names,
    )


class _FilterJit:
    """`equinox.filter_jit` semantics (arrays traced, everything else static and hashed), on a
    ``jax.jit`` that takes compiler options: on the CPU the diffrax solves (Kvaerno, the hybrid
    hard mode) compile with XLA's elemental emitters (``xla_cpu_use_fusion_emitters=False``),
    which halves their compile time at the same run time, while the Rosenbrock fast path keeps
    XLA's default fusion emitters, which run it ~1.5x faster (M0 clutching, Rodas5P: 0.052 against
    0.077 s, compile 3.0 against 1.6 s; bench/compile_time.py). ``options`` is a dict or a
    function of the call's arguments returning one. Inside an outer ``jit`` it inlines like any
    jitted function.

    Fails safe: whether the call is top-level (JAX allows compiler options only there) is asked
    of a private JAX function (``jax._src.core.trace_state_clean``); if that is missing or
    raises, the options are not used. If JAX or XLA rejects the options anyway (a nested call
    misclassified, an option a later XLA no longer knows), the call is repeated without them and
    they are switched off for this object (``options_disabled``). tests/test_fastpath.py covers
    all three paths."""

    def __init__(self, fn, options: dict | None = None):
        self.fn = fn
        self.options = _CPU_COMPILER_OPTIONS if options is None else options
        self.options_disabled = False
        self._jitted = {}

    def _get(self, top_level: bool = True, args=()):
        # compiler options are only allowed on a top-level jit (not inside jit/vmap/grad traces)
        options = self.options(*args) if callable(self.options) else self.options
        use = top_level and not self.options_disabled and jax.default_backend() == "cpu" and bool(options)
        key = (jax.default_backend(), tuple(sorted(options.items())) if use else None)
        if key not in self._jitted:
            opts = dict(options) if use else None

            def call(dynamic, static):
                treedef, static_leaves = static
                leaves = [s if d is None else d for d, s in zip(dynamic, static_leaves)]
                return self.fn(*jax.tree_util.tree_unflatten(treedef, leaves))

            self._jitted[key] = jax.jit(call, static_argnums=(1,), compiler_options=opts)
        return self._jitted[key]

    @staticmethod
    def _top_level() -> bool:
        try:
            module, name = _TRACE_STATE_CLEAN
            return bool(getattr(importlib.import_module(module), name)())
        except Exception:  # a private API: without it, never pass options
            return False

    @staticmethod
    def _split(args):
        leaves, treedef = jax.tree_util.tree_flatten(args)
        arr = [eqx.is_array(x) for x in leaves]
        dynamic = [x if a else None for x, a in zip(leaves, arr)]
        static_leaves = tuple(None if a else x for x, a in zip(leaves, arr))
        return dynamic, (treedef, static_leaves)

    @staticmethod
    def _rejects_options(exc: Exception) -> bool:
        msg = str(exc)
        return "compiler_options" in msg or "compile option" in msg

    def _run(self, method: str, args):
        dynamic, static = self._split(args)
        top = self._top_level()
        fn = self._get(top, args)
        try:
            return getattr(fn, method)(dynamic, static) if method else fn(dynamic, static)
        except Exception as exc:
            if not (top and not self.options_disabled and self._rejects_options(exc)):
                raise
            self.options_disabled = True
            fn = self._get(False, args)
            return getattr(fn, method)(dynamic, static) if method else fn(dynamic, static)

    def __call__(self, *args):
        return self._run("", args)

    def lower(self, *args):
        return self._run("lower", args)


_CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
# the private JAX function telling whether no trace is active (jit/vmap/grad): (module, name)
_TRACE_STATE_CLEAN = ("jax._src.core", "trace_state_clean")


def _solve_options(model, inputs, y0, t0, t1, ts, config, progress, event=None) -> dict:
    """The CPU compiler options of a solve: none (XLA's defaults) on the Rosenbrock fast path,
    `_CPU_COMPILER_OPTIONS` on the diffrax paths (see `_FilterJit`)."""
    fast = config.solver in ROSENBROCK and event is None and not progress and config.adjoint != "direct"
    return {} if fast else _CPU_COMPILER_OPTIONS


_solve_jit = _FilterJit(_solve_impl, options=_solve_options)


def _check_y0(model: PlantModel, y0) -> None:
    if not is_concrete(y0):
        return
    y = np.asarray(y0, dtype=float)
    if y.shape[-1] != model.n_states:
        raise ValueError(f"y0 for {model.name} needs {model.n_states} states {model.state_names}, got shape {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError(f"y0 must be finite, got {y}")
    for name in ("m_ch", "p_ch"):
        if name in model.state_names:
            v = y[..., model.state_names.index(name)]
            if not np.all(v > 0):
                raise ValueError(f"initial {name} must be > 0, got {v}")


def _needs_hybrid(model) -> bool:
    """Hard-mode M0 in its default discrete mode is solved phase by phase (`epcjax.hybrid`)."""
    mode = getattr(model, "mode", None)
    return (
        mode is not None
        and model.smoothing.hard
        and is_concrete(mode.friction)
        and int(np.asarray(mode.friction)) == 0
    )


def output_grid(t0: float, t1, n_save: int) -> Array:
    """``n_save`` equally spaced output times on [t0, t1]."""
    return jnp.linspace(t0, t1, n_save)


def solve(
    model: PlantModel,
    inputs: Input,
    y0,
    t1,
    *,
    t0: float = 0.0,
    ts=None,
    n_save: int = 1401,
    config: SolverConfig | None = None,
    throw: bool = True,
    progress: bool = False,
    scenario: str | None = None,
) -> Trajectory:
    """Integrate ``model`` under ``inputs`` from ``y0`` at ``t0`` to ``t1`` [s].

    Hard-mode M0 is solved phase by phase with events (`epcjax.hybrid`: exact stick-slip and
    current release), a
    host-side loop over jitted segments: use smooth models inside ``jit``/``vmap``.

    Args:
        ts: output times (default: ``n_save`` equally spaced points on [t0, t1]).
        config: `SolverConfig` (default: Rodas5P, rtol = atol = 1e-6; hard-mode M0 phases: Kvaerno5 + Newton).
        throw: raise `SolveError` on failure (only where values are concrete; inside
            ``jit``/``vmap`` inspect ``Trajectory.result_code`` instead).
        progress: show a tqdm progress bar (a separate compilation).
        scenario: a name for the error message.
    """
    config = SolverConfig() if config is None else config
    inputs = adapt_to_model(inputs, model)
    _check_y0(model, y0)
    y0 = jnp.asarray(y0, dtype=float)
    if ts is None:
        ts = output_grid(t0, t1, n_save)
    ts = jnp.asarray(ts, dtype=float)
    if _needs_hybrid(model):
        from .hybrid import solve_hybrid

        traj = solve_hybrid(model, inputs, y0, t0, t1, ts, config, progress=progress)
    else:
        traj = _solve_jit(model, inputs, y0, jnp.asarray(t0, dtype=float), jnp.asarray(t1, dtype=float), ts, config, progress)
    if throw:
        traj.check(scenario)
    return traj


def simulate(model: PlantModel, scenario: str, *, t1=None, **kwargs) -> Trajectory:
    """Run the named scenario of MODEL.md 6 on ``model`` (``t1`` overrides its horizon)."""
    from .scenarios import get_scenario

    setup = get_scenario(scenario).setup(model.name)
    return solve(model, setup.inputs, setup.y0, setup.t1 if t1 is None else t1, t0=setup.t0,
                 scenario=scenario, **kwargs)  # fmt: skip


def evaluate_outputs(model: PlantModel, inputs: Input, traj: Trajectory) -> dict[str, Array]:
    """The model's algebraic outputs (`PlantModel.outputs`) along a trajectory, shape (n_t, ...)."""
    return _outputs_jit(model, adapt_to_model(inputs, model), traj.t, traj.y)


@eqx.filter_jit
def _outputs_jit(model, inputs, t, y):
    return jax.vmap(lambda tt, yy: model.outputs(tt, yy, inputs(tt, yy, model)))(t, y)

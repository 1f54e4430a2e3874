"""No recompilation for new parameter values, initial states, input schedules, horizons or
tolerances: `equinox.debug.assert_max_traces` on the solve, and the jit cache of the
real entry point `epcjax.solvers.solve_jit` does not grow."""

from __future__ import annotations

import importlib

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import epcjax
from epcjax.inputs import adapt_to_model

solve_mod = importlib.import_module("epcjax.solvers")
T1 = 0.08  # past the first switching instant at 0.05 s


def _schedule(t_on, t_off):
    return epcjax.DutySchedule.from_pulses({"sl": [(t_on, t_off)], "bl": [(t_on, t_off)]}, pad_to=24)


def _variants(name):
    """(model, inputs, y0, t1, config) tuples that differ only in values."""
    model = epcjax.make_model(name)
    setup = epcjax.get_scenario("clutching").setup(name)
    y0 = jnp.asarray(setup.y0)
    cfg = epcjax.SolverConfig(solver="rodas5p")
    p2 = epcjax.params.replace(model.params, A_pst=0.024, V_d=6e-4, p_sup=9e5)
    model2 = eqx.tree_at(lambda m: m.params, model, p2)
    model3 = eqx.tree_at(lambda m: m.smoothing, model, model.smoothing.scaled(2.0))
    return [
        (model, setup.inputs, y0, T1, cfg),
        (model2, setup.inputs, y0, T1, cfg),  # new parameter values
        (model3, setup.inputs, y0, T1, cfg),  # new smoothing widths
        (model, setup.inputs, y0.at[0].mul(1.1), T1, cfg),  # new initial state
        (model, _schedule(0.01, 0.03), y0, T1, cfg),  # new schedule, same shape
        (model, setup.inputs, y0, 0.06, cfg),  # new horizon
        (model, setup.inputs, y0, T1, epcjax.SolverConfig(solver="rodas5p", rtol=1e-5, atol=1e-7)),  # tolerances
    ]


def test_solve_traces_once():
    """M1 (M2 shares its code path; M0 costs a 10 s compile more and is covered by the same
    static/traced split of `_solve_impl`'s arguments)."""
    traced = eqx.filter_jit(eqx.debug.assert_max_traces(importlib.import_module("epcjax.solvers._integrate")._solve_impl, max_traces=1))
    for model, inputs, y0, t1, cfg in _variants("m1"):
        inputs = adapt_to_model(inputs, model)
        ts = jnp.linspace(0.0, t1, 9)
        tr = traced(model, inputs, y0, jnp.asarray(0.0), jnp.asarray(t1, dtype=float), ts, cfg, False)
        assert int(tr.result_code) == 0


def _compilations() -> int:
    """Compilations over every jit `solve_jit` holds (with and without compiler options)."""
    return sum(fn._cache_size() for fn in solve_mod.solve_jit._jitted.values())


def test_public_solve_does_not_recompile():
    """epcjax.solve outside jit: one compilation of `solve_jit` for all the value changes."""
    variants = _variants("m2")
    model, inputs, y0, t1, cfg = variants[0]
    epcjax.solve(model, inputs, y0, t1, n_save=9, config=cfg)
    before = _compilations()
    assert before >= 1  # the first solve compiled through the cache we watch
    for model, inputs, y0, t1, cfg in variants[1:]:
        epcjax.solve(model, inputs, y0, t1, n_save=9, config=cfg)
    assert _compilations() == before
    # and the cache does register a real change of structure (a longer output grid)
    epcjax.solve(model, inputs, y0, t1, n_save=10, config=cfg)
    assert _compilations() == before + 1


def test_hybrid_friction_decision_does_not_recompile(monkeypatch):
    """The hard-mode (hybrid) solve decides stick or slip at every phase start through a jitted
    force evaluation; a phase start time passed as a Python float was static to equinox's
    filter_jit, so every phase recompiled it (~1 s each; 30 s of a 1.4 s clutching run)."""
    m0_mod = importlib.import_module("epcjax.models.m0")
    traces = []

    def counting(model, inputs, t, y):
        traces.append(float(jnp.size(t)))  # runs once per trace
        return m0_mod._piston_forces(model, inputs, t, y)

    monkeypatch.setattr(m0_mod, "_piston_forces_jit", eqx.filter_jit(counting))
    model = epcjax.make_model("m0", smoothing="hard")
    setup = epcjax.get_scenario("clutching").setup("m0")
    decisions = [model._friction_at_rest(setup.inputs, t, np.asarray(setup.y0)) for t in (0.0, 0.25, 0.61, 1.3)]
    assert len(traces) == 1, traces
    assert all(d in ((m0_mod.STICK, 0.0), (m0_mod.SLIP, 1.0), (m0_mod.SLIP, -1.0)) for d in decisions), decisions

"""Solving: failure reporting, input validation, IC2 corner sweeps (vmapped), no NaN."""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import epcjax
from epcjax.params import IC2_BOX
from epcjax.scenarios import get_scenario


def test_failure_names_model_scenario_code_and_time(models):
    cfg = epcjax.SolverConfig(max_steps=20)
    with pytest.raises(epcjax.SolveError) as err:
        epcjax.simulate(models["m2"], "clutching", n_save=11, config=cfg)
    msg = str(err.value)
    assert "M2" in msg and "clutching" in msg and "maximum number of solver steps" in msg
    assert "t = " in msg and "of 1.4 s" in msg and "after 20 steps" in msg
    tr = epcjax.simulate(models["m2"], "clutching", n_save=11, config=cfg, throw=False)
    assert not tr.ok and int(tr.result_code) == 1 and 0 < float(tr.t_reached) < 1.4


@pytest.mark.parametrize("y0,msg", [
    ([1e5, 0.0], "needs 3 states"),
    ([float("nan"), 0.0, 0.0], "finite"),
    ([-1e5, 0.0, 0.0], "p_ch must be > 0"),
])  # fmt: skip
def test_bad_initial_state_rejected(models, y0, msg):
    with pytest.raises(ValueError, match=msg):
        epcjax.solve(models["m1"], epcjax.DutySchedule.constant([0, 0, 0, 0]), jnp.asarray(y0), 0.01)


@pytest.mark.parametrize("kw,msg", [
    (dict(rtol=0.0), r"SolverConfig\.rtol must be > 0, got 0\.0"),
    (dict(atol=-1.0), r"SolverConfig\.atol must be > 0, got -1\.0"),
    (dict(solver="euler-ish"), r"solver must be one of .*'rodas5p'.*got 'euler-ish'"),
    (dict(root_finder="x"), r"root_finder must be one of .*'newton'.*got 'x'"),
])  # fmt: skip
def test_bad_solver_config_rejected_naming_the_field(kw, msg):
    """Each bad field is refused with its own message (caught: a check on the wrong field, e.g.
    rtol's message for atol, or a bare ValueError from elsewhere)."""
    with pytest.raises(ValueError, match=msg):
        epcjax.SolverConfig(**kw)


def test_mass_flow_input_on_duty_model_is_an_error(models):
    with pytest.raises(TypeError, match="takes valve duties"):
        epcjax.solve(models["m1"], epcjax.MassFlowSchedule.constant(1e-3), jnp.asarray([1e5, 0.0, 0.0]), 0.01)


CORNERS = np.array(list(itertools.product(*IC2_BOX.values())))  # 32 corners of IC2


@pytest.mark.parametrize("key,t1", [("m0", 0.45), ("m1", 1.4)])
def test_ic2_corner_sweep_finite(models, key, t1):
    """All 32 corners of the disturbance box run the clutching schedule without failure or NaN."""
    model = models[key]
    setup = get_scenario("clutching").setup(model.name)

    @eqx.filter_jit
    def run(d):
        p = epcjax.params.replace(model.params, **dict(zip(IC2_BOX, d)))
        m = eqx.tree_at(lambda mm: mm.params, model, p)
        return epcjax.solve(m, setup.inputs, setup.y0, t1, n_save=91, throw=False)

    tr = jax.vmap(run)(jnp.asarray(CORNERS))
    assert np.all(np.asarray(tr.result_code) == 0)
    assert np.all(np.isfinite(np.asarray(tr.y)))
    p_max = np.asarray(tr.y[:, :, tr.state_names.index("p_ch")]).max(axis=1)
    # a higher supply pressure fills to a higher pressure (same valve timing)
    hi = CORNERS[:, 1] == IC2_BOX["p_sup"][1]
    assert p_max[hi].mean() > p_max[~hi].mean()

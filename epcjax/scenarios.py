"""The named scenarios of MODEL.md 6: initial state, inputs and horizon for each model.

``get_scenario(name).setup(model)`` returns the initial state, the input and the horizon for
one model (``"m0"``, ``"m1"``, ``"m2"``). Duty schedules are padded to `N_SWITCH` switching
instants so that every scenario shares one compiled solve per model.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from .inputs import DutySchedule, Input, MaxMassFlow

N_SWITCH = 24  # every duty schedule is padded to this many switching instants

# (2.73): valves at rest, exhausted chamber; (2.75): chamber filled, clutch disengaged.
M0_EXHAUSTED = np.array([0.0] * 12 + [6.82e-4, 1e5, 0.0, 0.0])
M0_FILLED = np.array([0.0] * 12 + [43.93e-4, 4e5, 0.0, 15.43e-3])
M1_EXHAUSTED = np.array([1e5, 0.0, 0.0])
M1_FILLED = np.array([4e5, 0.0, 15.43e-3])
X_ENGAGE_REST = 15.43e-3  # m, rest stroke of the m2-engage-max run


def _m2_engage_rest_state() -> np.ndarray:
    """Rest state of M2 at x = 15.43 mm: p = p_amb + Fl2(x)/A_pst, v = 0 (nominal parameters).

    Computed once from the nominal parameters and then a fixed number, so S(0) = 0 (4.38).
    """
    from .characteristic import load_force_fl2
    from .params import default_params

    p = default_params("m2")
    fl2 = load_force_fl2(p.load, p.piston.c_hsp, p.piston.x_hsp0, X_ENGAGE_REST)
    p_ch = float(p.disturbances.p_amb + fl2 / p.piston.A_pst)
    return np.array([p_ch, 0.0, X_ENGAGE_REST])


def clutching_schedule() -> DutySchedule:
    """MODEL.md 6 `clutching`: both load valves on [0.05, 0.24); both exhaust valves on
    [0.40, 0.58); 7 big-exhaust pulses of 10 ms at 0.62, 0.67, ..., 0.92; both exhaust valves
    from 1.00 s to the end."""
    t_end = 10.0  # beyond every horizon
    pulses = [(0.62 + 0.05 * k, 0.62 + 0.05 * k + 0.01) for k in range(7)]
    return DutySchedule.from_pulses(
        {"sl": [(0.05, 0.24)], "bl": [(0.05, 0.24)], "se": [(0.40, 0.58), (1.00, t_end)],
         "be": [(0.40, 0.58)] + pulses + [(1.00, t_end)]},
        pad_to=N_SWITCH,
    )  # fmt: skip


@dataclass(frozen=True)
class Setup:
    """What a solve needs: initial state y0, input, time span [t0, t1] [s]."""

    y0: jnp.ndarray
    inputs: Input
    t0: float
    t1: float


@dataclass(frozen=True)
class Scenario:
    """A named run of MODEL.md 6."""

    name: str
    description: str
    t1: float
    models: tuple[str, ...]
    y0: dict  # model name -> initial state
    duty: DutySchedule | None = None
    m2_input: Input | None = None  # overrides the duty schedule on M2

    def setup(self, model: str) -> Setup:
        model = model.lower()
        if model not in self.models:
            raise ValueError(f"scenario {self.name!r} runs on {self.models}, not on {model!r}")
        y0 = jnp.asarray(self.y0[model], dtype=float)
        if model == "m2" and self.m2_input is not None:
            inp = self.m2_input
        else:
            inp = self.duty  # on M2 the solver wraps it as IdealValveFlow (3.17)
        return Setup(y0=y0, inputs=inp, t0=0.0, t1=self.t1)


def _duty_run(name, valves, t_on, t_off, t1, y0_m0, y0_m1, what) -> Scenario:
    duty = DutySchedule.from_pulses({v: [(t_on, t_off)] for v in valves}, pad_to=N_SWITCH)
    return Scenario(
        name=name,
        description=f"{what}: md = 1 on {'+'.join(valves)} for {t_on} <= t < {t_off} s, horizon {t1} s",
        t1=t1,
        models=("m0", "m1", "m2"),
        y0={"m0": y0_m0, "m1": y0_m1, "m2": y0_m1},
        duty=duty,
    )


def _build() -> dict[str, Scenario]:
    sc: dict[str, Scenario] = {}
    for tag, valves in (("small", ("sl",)), ("big", ("bl",)), ("both", ("sl", "bl"))):
        sc[f"disengage-{tag}"] = _duty_run(
            f"disengage-{tag}", valves, 0.05, 0.25, 0.7, M0_EXHAUSTED, M1_EXHAUSTED,
            "disengagement (Figs. 2.7-2.8)",
        )  # fmt: skip
    for tag, valves in (("small", ("se",)), ("big", ("be",)), ("both", ("se", "be"))):
        sc[f"engage-{tag}"] = _duty_run(
            f"engage-{tag}", valves, 0.05, 0.85, 1.4, M0_FILLED, M1_FILLED,
            "engagement (Figs. 2.9-2.10)",
        )  # fmt: skip
    sc["clutching"] = Scenario(
        name="clutching",
        description="real clutching (Fig. 3.4): fill, exhaust to the touch point, big-exhaust "
        "pulses, full exhaust; horizon 1.4 s",
        t1=1.4,
        models=("m0", "m1", "m2"),
        y0={"m0": M0_EXHAUSTED, "m1": M1_EXHAUSTED, "m2": M1_EXHAUSTED},
        duty=clutching_schedule(),
    )
    sc["m2-disengage-max"] = Scenario(
        name="m2-disengage-max",
        description="M2 with sigma_v = sigma_max(p_ch) (Fig. 4.2), horizon 0.2 s",
        t1=0.2,
        models=("m2",),
        y0={"m2": M1_EXHAUSTED},
        m2_input=MaxMassFlow(direction=1),
    )
    sc["m2-engage-max"] = Scenario(
        name="m2-engage-max",
        description="M2 from rest at 15.43 mm with sigma_v = sigma_min(p_ch) (Fig. 4.2), horizon 0.8 s",
        t1=0.8,
        models=("m2",),
        y0={"m2": _m2_engage_rest_state()},
        m2_input=MaxMassFlow(direction=-1),
    )
    return sc


VERIFICATION = tuple(f"{k}-{s}" for k in ("disengage", "engage") for s in ("small", "big", "both"))
NAMES = VERIFICATION + ("clutching", "m2-disengage-max", "m2-engage-max")


@functools.cache
def scenarios() -> dict[str, Scenario]:
    """All named scenarios (built on first use: they hold JAX arrays)."""
    return _build()


def get_scenario(name: str) -> Scenario:
    try:
        return scenarios()[name]
    except KeyError:
        raise KeyError(f"unknown scenario {name!r}; known: {', '.join(NAMES)}") from None

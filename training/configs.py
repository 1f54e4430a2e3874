"""Env keyword presets of the trainers: one table shared by PPO (`training.ppo`), the gradient
path (`training.apg`) and the reports (`training.returns`, `training.throughput`).

The keywords are those of `envs.gym_env.build` / `gymnasium.make`. Why these plants and solvers
(smooth in the action, fixed steps, their accuracy against the adaptive solve): docs/rl.md,
"The plant step".
"""

from __future__ import annotations

# M1 training env: the "flow" action (the agent is the position controller and the dynamic
# decomposition allocates the valves, as for SMC3), proportional ideal valves (smooth in the
# action), episode lengths jittered by up to 100 intervals, initial strokes by up to 1 mm.
TRAIN_ENV_M1 = dict(action="flow", pwm=False, length_jitter=100, x0_jitter=1e-3)
# The M1 training env's solver: this many fixed Rodas5P steps per 5 ms interval (no step-size
# control: a smooth function of state and action, one program for every state).
TRAIN_FIXED_STEPS_M1 = 4


def train_config(model: str = "m1") -> dict:
    """The env keywords `training.ppo.train_ppo` trains ``model`` on by default (a new dict).

    * ``"m2"``: the ``"sigma"`` action, fixed-step RK4, jittered lengths and initial strokes;
    * ``"m0"``: `TRAIN_ENV_M1` with the on/off PWM valves (``pwm=True``) and M0's default solver;
    * any other model (``"m1"``): `TRAIN_ENV_M1` with `TRAIN_FIXED_STEPS_M1` fixed Rodas5P
      steps per interval (``config=SolverConfig(...)``).
    """
    from epcjax.solvers import SolverConfig  # lazy: importing the presets imports no JAX

    if model == "m2":
        return dict(action="sigma", integrator="rk4", length_jitter=100, x0_jitter=1e-3)
    kw = dict(TRAIN_ENV_M1)
    if model == "m0":
        kw["pwm"] = True
        return kw
    kw["config"] = SolverConfig(solver="rodas5p", fixed_steps=TRAIN_FIXED_STEPS_M1)
    return kw


def env_config(model: str) -> dict:
    """The env keywords of the gradient path (`training.apg.train_apg`) for ``model`` (a new
    dict): ``"m2"``: the ``"sigma"`` action with fixed-step RK4; ``"m1"``: `train_config` of M1
    with fixed episode lengths (BPTT windows must tile an episode). ValueError otherwise: BPTT
    needs a smooth plant (M0's PWM has no useful gradient)."""
    if model == "m2":
        return dict(action="sigma", integrator="rk4")
    if model == "m1":
        kw = train_config("m1")
        kw.pop("length_jitter", None)
        return kw
    raise ValueError(f"the gradient path trains on 'm2' or 'm1' (smooth plants), got {model!r}")

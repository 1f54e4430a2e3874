"""Gymnasium environments around the epcjax plant: the agent commands the clutch actuator's
valves every 5 ms (docs/rl.md).

Importing ``envs`` registers (Gymnasium 1.x has no entry-point plugins):

* ``epcjax/ClutchM2-v0``: M2, action sigma_v in [-1, 1] scaled to the pressure-dependent limits;
* ``epcjax/ClutchM1-v0``: M1 (ideal valves), four duty cycles in [0, 1]^4 (``action="duty"``),
  the seven combinations of Fig. 5.8 (``action="discrete"``), a signed flow fraction
  (``action="signed"``) or a demanded mass flow (``action="flow"``; `envs.actions`);
* ``epcjax/ClutchM0-v0``: M0 (valve, power-stage and chamber dynamics inside each 5 ms step),
  the same actions.

``gymnasium.make("envs:epcjax/ClutchM1-v0")`` imports this package itself;
``gymnasium.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")`` returns the
vmapped `ClutchVectorEnv` (Gymnasium's default NEXT_STEP auto-reset; ``autoreset_mode="same_step"``
for SAME_STEP). The functional core (`envs.core.ClutchCore`: pure ``reset``/``step``)
is what fast training uses; `envs.gymnax_adapter` wraps it for rejax. One module per concern:
`envs.base` (step = transition + auto-reset), `envs.actions`, `envs.observations`,
`envs.rewards`, `envs.randomisation`, `envs.params`.
"""

from __future__ import annotations

from epcjax.gym_registration import IDS, MAX_EPISODE_STEPS, register  # one table, shared with `import epcjax`

register()


def __getattr__(name):  # lazy: importing envs stays light (no JAX compile, no RL library)
    if name in ("ClutchEnv",):
        from .gym_env import ClutchEnv

        return ClutchEnv
    if name in ("ClutchVectorEnv",):
        from .vector import ClutchVectorEnv

        return ClutchVectorEnv
    if name in ("ClutchCore", "EnvParams", "EnvState", "make_core"):
        from . import core

        return getattr(core, name)
    if name in ("ActionCoding",):
        from .actions import ActionCoding

        return ActionCoding
    raise AttributeError(f"module 'envs' has no attribute {name!r}")


__all__ = ["IDS", "MAX_EPISODE_STEPS", "register", "ClutchEnv", "ClutchVectorEnv", "ClutchCore", "EnvParams", "EnvState",
           "make_core", "ActionCoding"]

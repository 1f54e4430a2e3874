"""The Gymnasium ids of the clutch environments, registered by ``import epcjax`` and ``import envs``.

Gymnasium 1.x loads no entry-point plugins, so a package must call ``gymnasium.register`` when
it is imported. The entry points are strings: registering imports neither `envs` nor any RL
library, and ``gymnasium.make(id)`` imports `envs` when an environment is first made.
"""

from __future__ import annotations

MAX_EPISODE_STEPS = 300  # 1.5 s of 5 ms control intervals
IDS = ("epcjax/ClutchM2-v0", "epcjax/ClutchM1-v0", "epcjax/ClutchM0-v0")


def register() -> None:
    """Register the three ids (idempotent): M2 with a signed mass-flow action, M1 and M0 with
    the four valve commands (``action="duty"`` or ``"discrete"``, see `envs.gym_env.ClutchEnv`)."""
    import gymnasium

    for env_id in IDS:
        if env_id in gymnasium.registry:
            continue
        model = env_id.split("/")[1][len("Clutch"):-len("-v0")].lower()
        gymnasium.register(
            id=env_id,
            entry_point="envs.gym_env:ClutchEnv",
            vector_entry_point="envs.vector:ClutchVectorEnv",
            max_episode_steps=MAX_EPISODE_STEPS,
            kwargs={"model": model},
        )

"""A gymnax-compatible adapter of the functional core (rejax trains on gymnax environments).

``env, params = make_gymnax("epcjax/ClutchM1-v0", action="signed")`` gives a
`gymnax.environments.environment.Environment` whose ``step(key, state, action, params)`` returns
gymnax 0.0.9's 5-tuple ``(obs, state, reward, done, info)`` with ``done = terminated |
truncated`` and the core's same-step auto-reset. ``info`` keeps the two flags apart
(``info["terminated"]``, ``info["truncated"]``) and the ending episode's last observation
(``info["final_obs"]``; ``obs`` is then the next episode's first): what a learner needs to
bootstrap a time-limit end instead of treating it as terminal (`training.timelimit_ppo`).
gymnax is imported only here (the ``rl`` extra).
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from gymnax.environments import environment, spaces

from .core import OBS_BOUND, ClutchCore, EnvParams
from .gym_env import build


class GymnaxClutch(environment.Environment):
    """gymnax view of a `ClutchCore` (hashable by identity; the core is static)."""

    def __init__(self, core: ClutchCore, params: EnvParams):
        super().__init__()
        self.core = core
        self._default = params

    @property
    def default_params(self) -> EnvParams:
        return self._default

    @property
    def name(self) -> str:
        return f"epcjax/Clutch{self.core.model.upper()}-v0"

    @property
    def num_actions(self) -> int:
        return self.core.n_discrete if self.core.action.is_discrete else self.core.action_dim

    def step(self, key, state, action, params: EnvParams | None = None):
        params = self._default if params is None else params
        obs, state, reward, terminated, truncated, info = self.core.step(key, state, action, params)
        info = dict(info, terminated=terminated, truncated=truncated)
        return obs, state, reward, terminated | truncated, info

    def reset(self, key, params: EnvParams | None = None):
        params = self._default if params is None else params
        return self.core.reset(key, params)

    def step_env(self, key, state, action, params):
        return self.step(key, state, action, params)

    def reset_env(self, key, params):
        return self.reset(key, params)

    def observation_space(self, params: Any = None):
        return spaces.Box(-OBS_BOUND, OBS_BOUND, (self.core.obs_dim,), jnp.float32)

    def action_space(self, params: Any = None):
        if self.core.action.is_discrete:
            return spaces.Discrete(self.core.n_discrete)
        return spaces.Box(jnp.asarray(self.core.action_low, jnp.float32), jnp.asarray(self.core.action_high, jnp.float32),
                          (self.core.action_dim,), jnp.float32)  # fmt: skip


def make_gymnax(env_id: str = "epcjax/ClutchM1-v0", **kw) -> tuple[GymnaxClutch, EnvParams]:
    """``(env, params)`` for a registered id (or ``"m0"``/``"m1"``/``"m2"``) and the
    `envs.gym_env.build` keywords."""
    model = env_id.lower().split("/")[-1].replace("clutch", "").replace("-v0", "")
    core, params = build(model, **kw)
    return GymnaxClutch(core, params), params

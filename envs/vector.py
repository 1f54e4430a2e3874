"""`ClutchVectorEnv`: a `gymnasium.vector.VectorEnv` backed by the vmapped functional core.

One jitted ``vmap(step)`` advances all ``num_envs`` plants; each env auto-resets on its own in
the same step (``metadata["autoreset_mode"] = AutoresetMode.SAME_STEP``): for an env whose
episode ended, the returned observation is the first one of its next episode, the reward,
``terminated`` and ``truncated`` are those of the step that ended it, and
``info["final_obs"][i]`` (mask ``info["_final_obs"]``) holds its last observation. So every
transition of every env is kept, whichever step each env resets at (Gymnasium's
`FunctionalJaxVectorEnv` drops the transitions of the envs that do not reset and needs
array states; this one does neither).

Seeding: ``reset(seed=s)`` seeds env i with ``s + i``, ``reset(seed=[s_0, ...])`` with s_i;
each env keeps its own PRNG chain (the chain of a single `ClutchEnv` seeded with the same value).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .gym_env import action_space, build, compiled, observation_space


def _split_keys(keys):
    import jax

    global _SPLIT
    if _SPLIT is None:
        _SPLIT = jax.jit(jax.vmap(lambda k: tuple(jax.random.split(k))))
    return _SPLIT(keys)


_SPLIT = None


class ClutchVectorEnv(VectorEnv):
    """``num_envs`` clutch actuators stepped together (keywords as `envs.gym_env.ClutchEnv`;
    ``max_episode_steps`` is accepted as an alias of ``episode_steps``, as `gymnasium.make_vec`
    passes it)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20, "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 1, model: str = "m1", action: str | None = None, reference: Any = "random",
                 episode_steps: int | None = None, max_episode_steps: int | None = None,
                 render_mode: str | None = None, **kw):  # fmt: skip
        import jax

        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if episode_steps is None:
            episode_steps = max_episode_steps
        self.num_envs = int(num_envs)
        self.core, self.params = build(model, action, reference, episode_steps, **kw)
        self.single_observation_space = observation_space(self.core)
        self.single_action_space = action_space(self.core)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = render_mode
        self._reset_fn, self._step_fn = compiled(self.core, batched=True)
        self._split = _split_keys
        self._keys = None
        self._state = None
        self._last_info = None

    def _seed_keys(self, seed):
        import jax
        import jax.numpy as jnp

        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0] % (2**31 - 1))
        seeds = [seed + i for i in range(self.num_envs)] if np.isscalar(seed) else list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"need {self.num_envs} seeds, got {len(seeds)}")
        return jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])

    def reset(self, *, seed=None, options: dict | None = None):
        if seed is not None or self._keys is None:
            self._keys = self._seed_keys(seed)
        self._keys, sub = self._split(self._keys)
        obs, self._state = self._reset_fn(sub, self.params)
        return np.asarray(obs), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions)
        if self.core.action.is_discrete:
            a = a.astype(np.int32).reshape(self.num_envs)
        else:
            a = a.astype(np.float64).reshape(self.num_envs, self.core.action_dim)
        self._keys, sub = self._split(self._keys)
        obs, self._state, reward, terminated, truncated, info = self._step_fn(sub, self._state, a, self.params)
        info = {k: np.asarray(v) for k, v in info.items()}
        info["_final_obs"] = info["done"].astype(bool)
        self._last_info = info
        return (np.asarray(obs), np.asarray(reward, dtype=np.float64), np.asarray(terminated, bool),
                np.asarray(truncated, bool), info)  # fmt: skip

    def render(self):
        if self.render_mode != "rgb_array" or self._last_info is None:
            return None
        from .render import trajectory_image

        i = self._last_info
        return trajectory_image([(i["t"][0], i["x_ref"][0], i["x_pst"][0], i["p_ch"][0], i["valves_on"][0],
                                  i["t_off"][0], i["sigma"][0])], model=self.core.model)  # fmt: skip

    @property
    def state(self):
        """The batched `EnvState` of the core."""
        return self._state

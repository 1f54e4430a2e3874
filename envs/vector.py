"""`ClutchVectorEnv`: a `gymnasium.vector.VectorEnv` backed by the vmapped functional core.

One jitted ``vmap(step)`` advances all ``num_envs`` plants; each env auto-resets on its own, in
one of Gymnasium's two auto-reset modes (``autoreset_mode=``, declared in
``self.metadata["autoreset_mode"]``):

* ``AutoresetMode.NEXT_STEP`` (the default, Gymnasium's default; the mode that
  `gymnasium.wrappers.vector.NormalizeObservation` requires): the step that ends an episode
  returns that episode's last observation with its reward, ``terminated`` and ``truncated``; the
  next `step` call for that env ignores its action and returns the first observation of the new
  episode with reward 0 and ``terminated = truncated = False`` (``info["autoreset"][i]`` True,
  the other ``info`` entries of env i zero: no transition happened). The new episode is the one a
  single `envs.gym_env.ClutchEnv` with the same seed starts on its ``reset()``.
* ``AutoresetMode.SAME_STEP``: for an env whose episode ended, the returned observation is the
  first one of its next episode, the reward, ``terminated`` and ``truncated`` are those of the
  step that ended it, and ``info["final_obs"][i]`` (mask ``info["_final_obs"]``) holds its last
  observation. No call is spent on resets.

Both modes keep every transition of every env, whichever step each env resets at (Gymnasium's
`FunctionalJaxVectorEnv` drops the transitions of the envs that do not reset and needs array
states; this one does neither), and share one compiled step: the core resets an ending env inside
its step (`envs.base.Environment.step`); NEXT_STEP holds that new episode back for one call (a
masked `jnp.where` over the batched state and PRNG keys inside the same jitted step,
`vector_step`).

Seeding: ``reset(seed=s)`` seeds env i with ``s + i``, ``reset(seed=[s_0, ...])`` with s_i;
each env keeps its own PRNG chain (the chain of a single `ClutchEnv` seeded with the same value).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .gym_env import action_space, build, compiled, observation_space, vmapped

AUTORESET_MODES = {"next_step": AutoresetMode.NEXT_STEP, "same_step": AutoresetMode.SAME_STEP}


QUEUE = 1.0  # M0: the split scheme's queue lanes per env (`envs.core.ClutchCore` queue; docs/performance.md)


def as_autoreset_mode(mode: str | AutoresetMode) -> AutoresetMode:
    """``mode`` as an `AutoresetMode`: ``AutoresetMode.NEXT_STEP``/``SAME_STEP`` or their names
    (``"next_step"``, ``"same_step"``, any case, or Gymnasium's values ``"NextStep"``,
    ``"SameStep"``). ValueError otherwise (``DISABLED`` is not supported)."""
    if isinstance(mode, AutoresetMode) and mode in AUTORESET_MODES.values():
        return mode
    if isinstance(mode, str):
        key = mode.lower().replace("-", "_")
        key = {"nextstep": "next_step", "samestep": "same_step"}.get(key, key)
        if key in AUTORESET_MODES:
            return AUTORESET_MODES[key]
    raise ValueError(f"autoreset_mode must be AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, 'next_step' or "
                     f"'same_step', got {mode!r}")  # fmt: skip


def _split_each(keys):
    """``(keys', subkeys)``: every env's key (N, 2) split in two."""
    import jax

    return jax.vmap(lambda k: tuple(jax.random.split(k)))(keys)


@functools.cache
def _split():
    """`_split_each`, jitted once for the process (the vector env's `reset`)."""
    import jax

    return jax.jit(_split_each)


@functools.cache
def vector_step(core):
    """The vector env's jitted step of ``core`` (cached per core for the process; one compile
    serves both auto-reset modes):

    ``(keys', obs, state', reward, terminated, truncated, info) = f(keys, state, actions, params,
    hold)`` with keys (N, 2) uint32, the batched `EnvState`, actions (N, action_dim) or (N,),
    ``hold`` (N,) bool. Every env's key splits into its next key and the step's key, then the
    batched core step of `envs.gym_env.vmapped` (transition + same-step auto-reset). An env with
    ``hold[i]`` is left as it was: key, state and observation (``state.obs``) unchanged, reward 0,
    no flags, every ``info`` entry zero (the NEXT_STEP reset call, whose action is ignored)."""
    import jax
    import jax.numpy as jnp

    from .jit import jit

    step = vmapped(core)[1]

    def f(keys, state, actions, params, hold):
        def keep(old, new):
            return jax.tree_util.tree_map(
                lambda o, n: jnp.where(hold.reshape(hold.shape + (1,) * (n.ndim - 1)), o, n), old, new)

        nxt_keys, sub = _split_each(keys)
        obs, nxt, reward, terminated, truncated, info = step(sub, state, actions, params)
        zero = jax.tree_util.tree_map(jnp.zeros_like, info)
        return (keep(keys, nxt_keys), keep(state.obs, obs), keep(state, nxt), keep(jnp.zeros_like(reward), reward),
                terminated & ~hold, truncated & ~hold, keep(zero, info))  # fmt: skip

    return jit(f)


def _lanes(mask: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``mask`` (num_envs,) broadcast against ``v`` (num_envs, ...)."""
    return mask.reshape(mask.shape + (1,) * (v.ndim - 1))


class ClutchVectorEnv(VectorEnv):
    """``num_envs`` clutch actuators stepped together (keywords as `envs.gym_env.ClutchEnv`;
    ``max_episode_steps`` is accepted as an alias of ``episode_steps``, as `gymnasium.make_vec`
    passes it; ``autoreset_mode`` as `as_autoreset_mode` reads it, default ``AutoresetMode.NEXT_STEP``).

    `step` takes actions of shape (num_envs, action_dim) (continuous) or (num_envs,) (discrete)
    and returns observations (num_envs, obs_dim) float32, rewards (num_envs,) float64,
    ``terminated``/``truncated`` (num_envs,) bool and ``info``: the core's per-env entries, each
    with a leading num_envs axis, plus the mode's keys (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, model: str = "m1", action: str | None = None, reference: Any = "random",
                 episode_steps: int | None = None, max_episode_steps: int | None = None,
                 render_mode: str | None = None, autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
                 **kw):  # fmt: skip
        mode = as_autoreset_mode(autoreset_mode)
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if episode_steps is None:
            episode_steps = max_episode_steps
        self.num_envs = int(num_envs)
        self.metadata = dict(type(self).metadata, autoreset_mode=mode)  # per instance; the class dict stays
        self.autoreset_mode = mode
        if "queue" not in kw and str(model).lower() == "m0" and kw.get("integrator", "auto") in ("auto", "split"):
            kw["queue"] = QUEUE  # nothing differentiates a Gymnasium env: the split scheme's work queues
        self.core, self.params = build(model, action, reference, episode_steps, **kw)
        self.single_observation_space = observation_space(self.core)
        self.single_action_space = action_space(self.core)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = render_mode
        self._reset_fn = compiled(self.core, batched=True)[0]
        self._step_fn = vector_step(self.core)
        self._keys = None
        self._state = None
        self._needs_reset = np.zeros(self.num_envs, bool)  # NEXT_STEP: the envs whose episode ended last call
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
        """Start a new episode in every env: ``(obs (num_envs, obs_dim), {})``."""
        if seed is not None or self._keys is None:
            self._keys = self._seed_keys(seed)
        self._keys, sub = _split()(self._keys)
        obs, self._state = self._reset_fn(sub, self.params)
        self._needs_reset = np.zeros(self.num_envs, bool)
        return np.asarray(obs), {}

    def _actions(self, actions):
        a = np.asarray(actions)
        if self.core.action.is_discrete:
            return a.astype(np.int32).reshape(self.num_envs)
        return a.astype(np.float64).reshape(self.num_envs, self.core.action_dim)

    def step(self, actions):
        """Advance every env by one 5 ms interval (NEXT_STEP: an env whose episode ended in the
        previous call is reset instead; see the module docstring)."""
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        hold = self._needs_reset  # all False in SAME_STEP
        self._keys, obs, self._state, reward, terminated, truncated, info = self._step_fn(
            self._keys, self._state, self._actions(actions), self.params, hold)
        obs, reward = np.asarray(obs), np.asarray(reward, dtype=np.float64)
        terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
        info = {k: np.asarray(v) for k, v in info.items()}
        self._last_info = info
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            info["_final_obs"] = info["done"].astype(bool)
            return obs, reward, terminated, truncated, info
        # NEXT_STEP: the core has already reset the envs whose episode ends now; their new
        # episode is held back a call (``hold``), they return their last observation now
        done = info["done"].astype(bool)
        final_obs = info.pop("final_obs")
        info["autoreset"] = hold
        self._needs_reset = done
        return np.where(_lanes(done, obs), final_obs, obs), reward, terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array" or self._last_info is None:
            return None
        from .render import trajectory_image

        i = self._last_info
        return trajectory_image([(i["t"][0], i["x_ref"][0], i["x_pst"][0], i["p_ch"][0], i["valves_on"][0],
                                  i["t_off"][0], i["sigma"][0])], model=self.core.model)  # fmt: skip

    @property
    def state(self):
        """The batched `EnvState` of the core (NEXT_STEP: an env that ended its episode in the
        last call already holds the new episode's initial state)."""
        return self._state

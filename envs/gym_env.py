"""`ClutchEnv`: the standard `gymnasium.Env` (numpy in and out) around the functional core.

``gymnasium.make("epcjax/ClutchM1-v0", action="discrete", reference="engagement",
max_episode_steps=3600)``. Keyword arguments (all documented in `build`):

* model, action, pwm, currents, error_lowpass, n_preview, preview_stride, integrator: the static
  `ClutchCore` fields;
* reference (``"random"``, ``"step"``, ``"engagement"`` or a `Reference`), episode_steps,
  noise, randomize, length_jitter, x0_jitter, the reward weights w_track, w_pos, w_act, w_air,
  w_ic1, w_band, w_over, config (a `SolverConfig`), smoothing: `EnvParams` fields.

Seeding: ``reset(seed=s)`` starts the PRNG chain at ``jax.random.PRNGKey(s)``; every step
splits it. After an episode ends, ``reset()`` without a seed continues with the initial state
the core drew at the end of that episode (the auto-reset of the vector env), so a
`ClutchVectorEnv` seeded with ``[s_0, ..., s_{N-1}]`` and these envs seeded with ``s_i``
produce the same transitions.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .actions import ActionCoding
from .core import OBS_BOUND, REF_MODES, TS, ClutchCore, EnvParams

DEFAULT_EPISODE_STEPS = 300  # 1.5 s of 5 ms intervals (the registered max_episode_steps)
TEST_STEPS = {"step": 1800, "engagement": 3600}  # the Section 5.6 tests: 9 s and 18 s
CORE_KEYS = ("model", "action", "pwm", "currents", "error_lowpass", "n_preview", "preview_stride", "integrator",
             "rk4_substeps", "queue", "n_sub")
PARAM_KEYS = ("noise", "randomize", "length_jitter", "x0_jitter", "w_track", "w_pos", "w_act", "w_air", "w_ic1", "w_band",
              "w_over", "pulse_fraction", "config", "smoothing", "plant")  # fmt: skip


def build(model: str = "m1", action: str | ActionCoding | None = None, reference: Any = "random",
          episode_steps: int | None = None, **kw) -> tuple[ClutchCore, EnvParams]:  # fmt: skip
    """The core and its params from the wrapper keywords.

    Args:
        model: ``"m0"``, ``"m1"``, ``"m2"``.
        action: ``"sigma"`` (M2, default there), ``"duty"`` (M1/M0 default), ``"discrete"``,
            ``"signed"``, ``"flow"`` or an `envs.actions.ActionCoding`.
        reference: ``"random"`` (the training family), ``"step"``/``"engagement"`` (Section 5.6)
            or a `epcjax.control.sequences.Reference` with 12 segments.
        episode_steps: episode length in 5 ms intervals (default 300; 1800/3600 for the tests).
        kw: `ClutchCore` fields (pwm, currents, error_lowpass, n_preview, preview_stride, integrator,
            rk4_substeps, queue, n_sub) and `EnvParams` fields (noise, randomize, length_jitter, x0_jitter,
            w_track, w_pos, w_act, w_air, w_ic1, w_band, w_over, pulse_fraction, config, smoothing, plant).
    """
    unknown = set(kw) - set(CORE_KEYS) - set(PARAM_KEYS)
    if unknown:
        raise TypeError(f"unknown keyword(s) {sorted(unknown)}; allowed: {CORE_KEYS + PARAM_KEYS}")
    model = model.lower()
    if action is None:
        action = "sigma" if model == "m2" else "duty"
    core = ClutchCore(model=model, action=action, **{k: kw[k] for k in CORE_KEYS if k in kw})
    pk = {k: kw[k] for k in PARAM_KEYS if k in kw}
    if isinstance(reference, str):
        if reference not in REF_MODES or reference == "custom":
            raise ValueError(f"reference must be one of ('random', 'step', 'engagement') or a Reference, got {reference!r}")
        pk["ref_mode"] = reference
        steps = TEST_STEPS.get(reference, DEFAULT_EPISODE_STEPS)
    else:
        pk["ref_mode"] = "custom"
        pk["custom_ref"] = reference
        steps = int(round(float(reference.horizon) / TS))
    pk["max_steps"] = int(steps if episode_steps is None else episode_steps)
    if pk["max_steps"] < 1:
        raise ValueError(f"episode_steps must be >= 1, got {pk['max_steps']}")
    return core, core.default_params(**pk)


def observation_space(core: ClutchCore) -> spaces.Box:
    return spaces.Box(-OBS_BOUND, OBS_BOUND, (core.obs_dim,), np.float32)


def action_space(core: ClutchCore) -> spaces.Space:
    if core.action.is_discrete:
        return spaces.Discrete(core.n_discrete)
    return spaces.Box(core.action_low.astype(np.float32), core.action_high.astype(np.float32), (core.action_dim,),
                      np.float32)  # fmt: skip


_COMPILED: dict = {}


def vmapped(core: ClutchCore):
    """``(reset, step)`` of ``core`` over a leading batch axis of keys, states and actions (the
    `EnvParams` shared), not jitted (to jit, or to call inside another jitted function)."""
    import jax

    return jax.vmap(core.reset, in_axes=(0, None)), jax.vmap(core.step, in_axes=(0, 0, 0, None))


def compiled(core: ClutchCore, batched: bool):
    """Jitted (reset, step) of ``core``, cached per core (and batched or not) for the process."""
    from .jit import jit

    key = (core, batched)
    if key not in _COMPILED:
        if batched:
            r, s = (jit(f) for f in vmapped(core))
        else:
            r, s = jit(core.reset), jit(core.step)
        _COMPILED[key] = (r, s)
    return _COMPILED[key]


def keyed_step(core: ClutchCore):
    """``(key', obs, state', reward, terminated, truncated, info) = f(key, state, action,
    params)``: ``key`` splits into the next key and the step's key (as every lane of
    `envs.vector.vector_step` does), then `ClutchCore.step`; jitted once per core. Why: the split
    inside the program saves the single env a dispatch per step."""
    key = (core, "keyed")
    if key not in _COMPILED:
        import jax

        from .jit import jit

        def f(k, state, action, params):
            nxt, sub = jax.random.split(k)
            return (nxt, *core.step(sub, state, action, params))

        _COMPILED[key] = jit(f)
    return _COMPILED[key]


def to_numpy_info(info: dict) -> dict:
    out = {}
    for k, v in info.items():
        a = np.asarray(v)
        out[k] = a.item() if a.ndim == 0 else a
    return out


class ClutchEnv(gym.Env):
    """One clutch actuator, the agent commanding its valves every 5 ms (see `envs.core`).

    ``render_mode="rgb_array"``: `render` returns an RGB image of the last ``history`` steps
    (reference and stroke, chamber pressure, valve states).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, model: str = "m1", action: str | None = None, reference: Any = "random",
                 episode_steps: int | None = None, render_mode: str | None = None, history: int = 400, **kw):  # fmt: skip
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.core, self.params = build(model, action, reference, episode_steps, **kw)
        self.observation_space = observation_space(self.core)
        self.action_space = action_space(self.core)
        self.render_mode = render_mode
        self._reset_fn = compiled(self.core, batched=False)[0]
        self._keyed_step = keyed_step(self.core)
        self._key = None
        self._state = None
        self._pending = None  # (obs, state) drawn by the core's auto-reset at the end of an episode
        self._hist = deque(maxlen=int(history))

    # -- gymnasium API ----------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        import jax

        super().reset(seed=seed)
        if seed is not None or self._key is None:
            s = seed if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
            self._key = jax.random.PRNGKey(s)
            self._pending = None
        if self._pending is not None:
            obs, state = self._pending
        else:
            self._key, sub = jax.random.split(self._key)
            obs, state = self._reset_fn(sub, self.params)
        self._pending = None
        self._state = state
        self._hist.clear()
        return np.asarray(obs), {"t": 0.0}

    def step(self, action):
        import jax

        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action)
        if self.core.action.is_discrete:
            a = np.asarray(int(a.reshape(())), dtype=np.int32)
        else:
            a = a.astype(np.float64).reshape(self.core.action_dim)
        self._key, obs, state, reward, terminated, truncated, info = self._keyed_step(self._key, self._state, a,
                                                                                     self.params)  # fmt: skip
        # one transfer of everything the caller reads (the state and key stay on the device)
        obs, reward, terminated, truncated, info = jax.device_get((obs, reward, terminated, truncated, info))
        info = {k: v.item() if v.ndim == 0 else v for k, v in info.items()}
        done = bool(info["done"])
        final_obs = info.pop("final_obs")
        if done:
            self._pending = (obs, state)
            obs_out = final_obs
        else:
            obs_out = obs
        self._state = state
        self._hist.append((info["t"], info["x_ref"], info["x_pst"], info["p_ch"], np.asarray(info["valves_on"]),
                           np.asarray(info["t_off"]), info.get("sigma", 0.0)))  # fmt: skip
        return np.asarray(obs_out, dtype=np.float32), float(reward), bool(terminated), bool(truncated), info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from .render import trajectory_image

        return trajectory_image(list(self._hist), model=self.core.model)

    @property
    def state(self):
        """The core's `EnvState` (read-only use: privileged baselines such as SMC read it)."""
        return self._state

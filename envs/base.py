"""The functional environment base: ``step`` = ``transition`` + same-step auto-reset."""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import PRNGKeyArray


class Environment(eqx.Module):
    """Abstract: a pure environment on pytrees (jit and vmap).

    Subclasses implement ``reset(key, params) -> (obs, state)`` and ``transition(key, state,
    action, params) -> (obs, state, reward, terminated, truncated, info)`` with ``info["done"]``
    (the episode ended in this transition). `step` adds the auto-reset.
    """

    @abc.abstractmethod
    def reset(self, key: PRNGKeyArray, params):
        """``(obs, state)`` of a new episode."""

    @abc.abstractmethod
    def transition(self, key: PRNGKeyArray, state, action, params):
        """One step without the auto-reset: ``(obs, state, reward, terminated, truncated, info)``."""

    def step(self, key: PRNGKeyArray, state, action, params):
        """`transition`, then the auto-reset in the same step.

        ``key`` splits into the transition's key and the reset's. Where ``info["done"]``, the
        returned observation and state are those of `reset` (the first of the next episode);
        reward, terminated, truncated and ``info`` are always the transition's (so the ending
        transition is kept whole; an env that keeps its last observation puts it in ``info``).
        Each env of a vmapped batch resets on its own. Returns ``(obs, state, reward,
        terminated, truncated, info)``.
        """
        k_step, k_reset = jax.random.split(key)
        obs, nxt, reward, terminated, truncated, info = self.transition(k_step, state, action, params)
        done = info["done"]
        obs_r, state_r = self.reset(k_reset, params)
        state_out = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), state_r, nxt)
        obs_out = jnp.where(done, obs_r, obs)
        return obs_out, state_out, reward, terminated, truncated, info

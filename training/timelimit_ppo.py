"""`TimeLimitPPO`: rejax's PPO with a time limit kept apart from a termination.

Every episode of the clutch env ends by its time limit (``truncated``; ``terminated`` is always
False), the observation has no time feature and the episode lengths are jittered. rejax 0.1.3's
PPO sees gymnax's single ``done = terminated | truncated`` and treats every episode end as
terminal: the GAE's bootstrap value after the last step of an episode is 0, so every value
target near an episode end is biased towards the end of the return, at states the critic
cannot tell apart from mid-episode ones. This subclass keeps the two apart, as Brax's PPO does
with its ``truncation`` mask:

* after a terminated step the bootstrap is 0 (as in rejax);
* after a truncated one it is the critic's value of the episode's last observation
  (``info["final_obs"]`` of `envs.gymnax_adapter.GymnaxClutch`: the observation before the
  core's same-step auto-reset; with observation normalisation, normalised with the running
  statistics the next observation is normalised with);
* either way the advantage recursion stops at the episode boundary.

A solver failure ends an episode as truncated (`envs.core.ClutchCore`) and is bootstrapped
likewise (a terminal 0 would reward failing: the rewards are negative).

rejax use: the subclass overrides `rejax.PPO.collect_trajectories` (rejax's own code with the
flags and the final value added; the random draws are rejax's, so both PPOs draw the same
actions from the same parameters) and `rejax.PPO.calculate_gae`, and relies on rejax 0.1.3's
train-state fields (``rng``, ``actor_ts``, ``critic_ts``, ``env_state``, ``last_obs``,
``last_done``, ``global_step``, ``obs_rms_state``, ``rew_rms_state``) and mixin methods
(``vmap_step``, ``update_and_normalize_obs``, ``normalize_obs``, ``update_and_normalize_rew``):
pinned with rejax ==0.1.3.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from rejax import PPO
from rejax.algos.ppo import Trajectory


class Transition(Trajectory):
    """rejax's `Trajectory` (leaves (num_steps, num_envs, ...)) plus the two fields of the
    bootstrap: ``done`` is the episode boundary (terminated or truncated), ``truncated`` a
    boundary that is not a termination, ``final_value`` the critic's value of the step's last
    observation before any auto-reset (the bootstrap where ``truncated``)."""

    truncated: jax.Array
    final_value: jax.Array


class TimeLimitPPO(PPO):
    """`rejax.PPO` bootstrapping truncated transitions from V(final observation) (module
    docstring). Created and trained as `rejax.PPO`; needs an env whose ``step`` info carries
    ``terminated``, ``truncated`` and ``final_obs`` (`envs.gymnax_adapter.GymnaxClutch`)."""

    def collect_trajectories(self, ts):
        def env_step(ts, unused):
            # rejax 0.1.3's env_step (rejax/algos/ppo.py), unchanged but for the marked lines
            rng, new_rng = jax.random.split(ts.rng)
            ts = ts.replace(rng=rng)
            rng_steps, rng_action = jax.random.split(new_rng, 2)
            rng_steps = jax.random.split(rng_steps, self.num_envs)
            unclipped_action, log_prob = self.actor.apply(
                ts.actor_ts.params, ts.last_obs, rng_action, method="action_log_prob")
            value = self.critic.apply(ts.critic_ts.params, ts.last_obs)
            if self.discrete:
                action = unclipped_action
            else:
                space = self.env.action_space(self.env_params)
                action = jnp.clip(unclipped_action, space.low, space.high)
            next_obs, env_state, reward, done, info = self.vmap_step(rng_steps, ts.env_state, action, self.env_params)
            final_obs = info["final_obs"].astype(next_obs.dtype)  # added: the last obs before an auto-reset
            if self.normalize_observations:
                obs_rms_state, next_obs = self.update_and_normalize_obs(ts.obs_rms_state, next_obs)
                final_obs = self.normalize_obs(obs_rms_state, final_obs)  # added: the same statistics
                ts = ts.replace(obs_rms_state=obs_rms_state)
            if self.normalize_rewards:
                rew_rms_state, reward = self.update_and_normalize_rew(ts.rew_rms_state, reward, done)
                ts = ts.replace(rew_rms_state=rew_rms_state)
            final_value = self.critic.apply(ts.critic_ts.params, final_obs)  # added
            truncated = info["truncated"] & ~info["terminated"]  # added
            transition = Transition(ts.last_obs, unclipped_action, log_prob, reward, value, done, truncated,
                                    final_value)  # fmt: skip
            ts = ts.replace(env_state=env_state, last_obs=next_obs, last_done=done,
                            global_step=ts.global_step + self.num_envs)  # fmt: skip
            return ts, transition

        return jax.lax.scan(env_step, ts, None, self.num_steps)

    def calculate_gae(self, trajectories, last_val):
        """``(advantages, targets)`` (num_steps, num_envs): GAE(gamma, lambda) with the value
        after step t = 0 if it terminated, ``final_value`` if it was truncated, the next step's
        value otherwise (``last_val`` after the last step); targets = advantages + values."""

        def backward(carry, tr):
            advantage, next_value = carry
            after = jnp.where(tr.done, jnp.where(tr.truncated, tr.final_value, 0.0), next_value)
            delta = tr.reward.squeeze() + self.gamma * after - tr.value
            advantage = delta + self.gamma * self.gae_lambda * (1 - tr.done) * advantage
            return (advantage, tr.value), advantage

        _, advantages = jax.lax.scan(backward, (jnp.zeros_like(last_val), last_val), trajectories, reverse=True)
        return advantages, advantages + trajectories.value

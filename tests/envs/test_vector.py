"""The vector env keeps every transition: N vmapped envs equal N single envs stepped with the
same seeds and actions, across auto-resets that happen at different steps in different envs."""

from __future__ import annotations

import numpy as np

from envs.gym_env import ClutchEnv
from envs.vector import ClutchVectorEnv

# The registered M2 env (its single-env step is compiled once per session, shared with the
# m2_env fixture); the random reference family with episodes of 12 - U{0..8} intervals, so the
# three envs end their episodes at different steps.
KW = dict(model="m2", episode_steps=12, length_jitter=8)
SEEDS = [11, 12, 13]


def test_vector_env_equals_single_envs_across_resets_at_different_steps():
    venv = ClutchVectorEnv(num_envs=3, **KW)
    singles = [ClutchEnv(**KW) for _ in SEEDS]
    obs_v, _ = venv.reset(seed=SEEDS)
    for i, (env, s) in enumerate(zip(singles, SEEDS)):
        np.testing.assert_allclose(obs_v[i], env.reset(seed=s)[0], rtol=1e-6, atol=1e-6)
    rng = np.random.default_rng(0)
    ends = [[] for _ in SEEDS]
    n_transitions = 0
    for k in range(30):
        a = rng.uniform(-1, 1, (3, 1)).astype(np.float32)
        obs_v, r_v, te_v, tr_v, info_v = venv.step(a)
        for i, env in enumerate(singles):
            o, r, te, tr, info = env.step(a[i])
            n_transitions += 1
            np.testing.assert_allclose(r_v[i], r, rtol=1e-6, atol=1e-9)
            assert (te_v[i], tr_v[i]) == (te, tr)
            assert info_v["_final_obs"][i] == (te or tr)
            if te or tr:
                ends[i].append(k)
                # the finished episode's last observation is kept, the returned one starts the next
                np.testing.assert_allclose(info_v["final_obs"][i], o, rtol=1e-6, atol=1e-6)
                o_next, _ = env.reset()
                np.testing.assert_allclose(obs_v[i], o_next, rtol=1e-6, atol=1e-6)
                assert not np.allclose(o_next, o)
            else:
                np.testing.assert_allclose(obs_v[i], o, rtol=1e-6, atol=1e-6)
    assert all(len(e) >= 2 for e in ends), ends  # every env reset at least twice
    assert len({tuple(e) for e in ends}) == 3, ends  # ... at different steps
    assert n_transitions == 90


def test_vector_seeding_is_reproducible_and_per_env():
    venv = ClutchVectorEnv(num_envs=3, **KW)
    o1, _ = venv.reset(seed=5)
    o2, _ = venv.reset(seed=5)
    np.testing.assert_array_equal(o1, o2)
    assert not np.allclose(o1[0], o1[1])  # env i is seeded with 5 + i: different references
    o3, _ = venv.reset(seed=[5, 6, 7])
    np.testing.assert_array_equal(o1, o3)

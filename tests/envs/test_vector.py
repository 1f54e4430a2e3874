"""The vector env keeps every transition: N vmapped envs equal N single envs stepped with the
same seeds and actions, across auto-resets that happen at different steps in different envs, in
both of Gymnasium's auto-reset modes; Gymnasium's vector wrappers run on it."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import ClipAction, NormalizeObservation, NormalizeReward, RecordEpisodeStatistics

from envs.gym_env import ClutchEnv
from envs.vector import ClutchVectorEnv

# The registered M2 env (its single-env step is compiled once per session, shared with the
# m2_env fixture); the random reference family with episodes of 12 - U{0..8} intervals, so the
# three envs end their episodes at different steps. Every vector env below shares one compile.
KW = dict(model="m2", episode_steps=12, length_jitter=8)
SEEDS = [11, 12, 13]
MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP]


def _actions(n_steps: int, seed: int = 0, scale: float = 1.0):
    return np.random.default_rng(seed).uniform(-scale, scale, (n_steps, len(SEEDS), 1)).astype(np.float32)


def _close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)


def test_same_step_equals_single_envs_across_resets_at_different_steps():
    venv = ClutchVectorEnv(num_envs=3, autoreset_mode="same_step", **KW)
    singles = [ClutchEnv(**KW) for _ in SEEDS]
    obs_v, _ = venv.reset(seed=SEEDS)
    for i, (env, s) in enumerate(zip(singles, SEEDS)):
        _close(obs_v[i], env.reset(seed=s)[0])
    ends = [[] for _ in SEEDS]
    n_transitions = 0
    for k, a in enumerate(_actions(30)):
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
                _close(info_v["final_obs"][i], o)
                o_next, _ = env.reset()
                _close(obs_v[i], o_next)
                assert not np.allclose(o_next, o)
            else:
                _close(obs_v[i], o)
    assert all(len(e) >= 2 for e in ends), ends  # every env reset at least twice
    assert len({tuple(e) for e in ends}) == 3, ends  # ... at different steps
    assert n_transitions == 90


def test_next_step_equals_single_envs_transition_for_transition():
    """The ending step returns the episode's last observation; the next call ignores the action
    and returns the single env's ``reset()`` observation with reward 0 and no flags; the two then
    go on alike (same PRNG chains: the reset call draws nothing)."""
    venv = ClutchVectorEnv(num_envs=3, **KW)  # the default mode
    assert venv.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    singles = [ClutchEnv(**KW) for _ in SEEDS]
    obs_v, _ = venv.reset(seed=SEEDS)
    for i, (env, s) in enumerate(zip(singles, SEEDS)):
        _close(obs_v[i], env.reset(seed=s)[0])
    pending, resets, n_transitions = [False] * 3, [[] for _ in SEEDS], 0
    for k, a in enumerate(_actions(36)):
        obs_v, r_v, te_v, tr_v, info_v = venv.step(a)
        assert "final_obs" not in info_v
        for i, env in enumerate(singles):
            assert bool(info_v["autoreset"][i]) == pending[i]
            if pending[i]:
                (o, _), r, te, tr = env.reset(), 0.0, False, False
                resets[i].append(k)
                assert info_v["episode_length"][i] == 0 and info_v["reward_track"][i] == 0  # no transition
            else:
                o, r, te, tr, info = env.step(a[i])
                n_transitions += 1
                assert info_v["episode_length"][i] == info["episode_length"]
            _close(obs_v[i], o)
            np.testing.assert_allclose(r_v[i], r, rtol=1e-6, atol=1e-9)
            assert (bool(te_v[i]), bool(tr_v[i])) == (te, tr)
            pending[i] = te or tr
    assert all(len(r) >= 2 for r in resets), resets
    assert len({tuple(r) for r in resets}) == 3, resets
    assert n_transitions == 3 * 36 - sum(map(len, resets))


def test_vector_seeding_is_reproducible_and_per_env():
    venv = ClutchVectorEnv(num_envs=3, **KW)
    o1, _ = venv.reset(seed=5)
    o2, _ = venv.reset(seed=5)
    np.testing.assert_array_equal(o1, o2)
    assert not np.allclose(o1[0], o1[1])  # env i is seeded with 5 + i: different references
    o3, _ = venv.reset(seed=[5, 6, 7])
    np.testing.assert_array_equal(o1, o3)


def test_the_autoreset_mode_argument():
    for arg, mode in [("same_step", AutoresetMode.SAME_STEP), ("NextStep", AutoresetMode.NEXT_STEP),
                      (AutoresetMode.SAME_STEP, AutoresetMode.SAME_STEP)]:  # fmt: skip
        venv = ClutchVectorEnv(num_envs=2, autoreset_mode=arg, **KW)
        assert venv.metadata["autoreset_mode"] is mode and venv.autoreset_mode is mode
    assert ClutchVectorEnv.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP  # the class dict is not mutated
    venv = gymnasium.make_vec("epcjax/ClutchM2-v0", num_envs=2, vectorization_mode="vector_entry_point",
                              autoreset_mode="same_step", **KW)  # fmt: skip
    assert venv.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    for bad in ("disabled", AutoresetMode.DISABLED, "sideways", 1):
        with pytest.raises(ValueError, match=r"autoreset_mode must be .*'same_step', got"):
            ClutchVectorEnv(num_envs=2, autoreset_mode=bad, **KW)


def _pair(mode, wrapper=None, **wkw):
    """``(wrapped, bare)``: two vector envs of ``mode`` reset with the same seeds."""
    w = ClutchVectorEnv(num_envs=3, autoreset_mode=mode, **KW)
    w = w if wrapper is None else wrapper(w, **wkw)
    bare = ClutchVectorEnv(num_envs=3, autoreset_mode=mode, **KW)
    return w, bare, w.reset(seed=SEEDS)[0], bare.reset(seed=SEEDS)[0]


def test_normalize_observation_needs_next_step_and_normalises_with_its_running_statistics():
    # Gymnasium's own error (`VectorObservationWrapper`)
    with pytest.raises(ValueError, match=r"Expected autoreset_mode to be NEXT_STEP.*, got AutoresetMode.SAME_STEP"):
        NormalizeObservation(ClutchVectorEnv(num_envs=3, autoreset_mode="same_step", **KW))
    env, bare, o_w, o_b = _pair(AutoresetMode.NEXT_STEP, NormalizeObservation)
    seen = [o_b]
    for a in _actions(20):
        o_w, *_ = env.step(a)
        seen.append(bare.step(a)[0])
    seen = np.concatenate(seen)  # every observation the wrapper saw (reset calls included)
    rms = env.obs_rms
    np.testing.assert_allclose(rms.mean, seen.mean(0), rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(rms.var, seen.var(0), rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(o_w, (seen[-3:] - rms.mean) / np.sqrt(rms.var + env.epsilon), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.name)
def test_normalize_reward_on_both_modes(mode):
    env, bare, *_ = _pair(mode, NormalizeReward, gamma=0.9)
    n_active = 0
    for a in _actions(20):
        _, r_w, *_ = env.step(a)
        _, r_b, _, _, info = bare.step(a)
        np.testing.assert_allclose(r_w, r_b / np.sqrt(env.return_rms.var + env.epsilon), rtol=1e-6)
        n_active += 3 - int(info.get("autoreset", np.zeros(3)).sum())  # NEXT_STEP's reset calls are skipped
    assert env.return_rms.count == pytest.approx(1e-4 + n_active)
    assert (n_active < 60) == (mode is AutoresetMode.NEXT_STEP)


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.name)
def test_record_episode_statistics_equals_the_sums_by_hand(mode):
    env = RecordEpisodeStatistics(ClutchVectorEnv(num_envs=3, autoreset_mode=mode, **KW))
    env.reset(seed=SEEDS)
    ret, length, episodes = np.zeros(3), np.zeros(3, int), 0
    for a in _actions(30):
        _, r, te, tr, info = env.step(a)
        live = ~info.get("autoreset", np.zeros(3, bool))  # NEXT_STEP: a reset call is no transition
        ret[live] += r[live]
        length[live] += 1
        done = te | tr
        if done.any():
            np.testing.assert_array_equal(info["_episode"], done)
            np.testing.assert_allclose(info["episode"]["r"][done], ret[done], rtol=1e-12)
            np.testing.assert_array_equal(info["episode"]["l"][done], length[done])
            # ... and the core's own episode totals
            np.testing.assert_allclose(info["episode"]["r"][done], info["episode_return"][done], rtol=1e-9)
            np.testing.assert_array_equal(info["episode"]["l"][done], info["episode_length"][done])
            episodes += int(done.sum())
            ret[done], length[done] = 0.0, 0
    assert episodes >= 6 and len(env.return_queue) == episodes


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.name)
def test_clip_action_on_both_modes(mode):
    env, bare, *_ = _pair(mode, ClipAction)
    low, high = env.single_action_space.low, env.single_action_space.high
    for a in _actions(15, scale=3.0):
        o_w, r_w, te_w, tr_w, _ = env.step(a)
        o_b, r_b, te_b, tr_b, _ = bare.step(np.clip(a, low, high))
        np.testing.assert_array_equal(o_w, o_b)
        np.testing.assert_array_equal(r_w, r_b)
        np.testing.assert_array_equal(te_w | tr_w, te_b | tr_b)


@pytest.mark.slow
def test_m0_vector_equals_single_envs_and_a_failing_lane_truncates_alone(monkeypatch):
    """M0 (the split scheme, the env's default): three vmapped envs equal three single envs step
    for step; then a plant the solver cannot integrate (V_d = NaN) put into lane 1 only truncates
    lane 1 with ``info["failure"]``, every lane's observation and reward stay finite, and lanes 0
    and 2 go on exactly as their single envs (a failure does not leak across the batch: the
    vector env runs the split scheme's blocks on work queues, each block to its own end)."""
    import equinox as eqx

    from epcjax.solvers import _waveform

    # real queues at 3 envs (12 valve blocks on 3 queue lanes, 3 chamber blocks on 1), not the
    # vmapped loops that the 16-lane floor gives a batch this small
    monkeypatch.setattr(_waveform, "MIN_QUEUE_LANES", 1)
    kw = dict(model="m0", action="discrete", episode_steps=50)  # the single env compiled by test_check_env
    seeds = [5, 6, 7]
    venv = ClutchVectorEnv(num_envs=3, autoreset_mode="same_step", **kw)
    assert venv.core.queue == 1.0 and venv.core.integrator_kind == "split"
    singles = [gymnasium.make("epcjax/ClutchM0-v0", **kw).unwrapped for _ in seeds]
    obs_v, _ = venv.reset(seed=seeds)
    for i, (env, s) in enumerate(zip(singles, seeds)):
        _close(obs_v[i], env.reset(seed=s)[0])
    actions = np.array([[3, 1, 0], [3, 5, 6], [2, 3, 4]], dtype=np.int32)  # fills, exhausts, holds
    for a in actions[:-1]:
        obs_v, r_v, _, tr_v, info_v = venv.step(a)
        for i, env in enumerate(singles):
            o, r, _, tr, info = env.step(int(a[i]))
            _close(obs_v[i], o)
            np.testing.assert_allclose(r_v[i], r, rtol=1e-6, atol=1e-9)
            assert not tr_v[i] and not info_v["failure"][i] and not info["failure"]
    state = venv.state
    venv._state = eqx.tree_at(lambda s: s.plant.chamber.V_d, state, state.plant.chamber.V_d.at[1].set(np.nan))
    a = actions[-1]
    obs_v, r_v, te_v, tr_v, info_v = venv.step(a)
    assert info_v["failure"].tolist() == [False, True, False]
    assert tr_v.tolist() == [False, True, False] and not te_v.any()
    assert np.all(np.isfinite(obs_v)) and np.all(np.isfinite(r_v)) and np.all(np.isfinite(info_v["final_obs"]))
    assert np.isfinite(info_v["x_pst"]).all() and np.isfinite(info_v["p_ch"]).all()
    for i in (0, 2):
        o, r, _, tr, info = singles[i].step(int(a[i]))
        _close(obs_v[i], o)
        np.testing.assert_allclose(r_v[i], r, rtol=1e-6, atol=1e-9)
        assert not info["failure"]

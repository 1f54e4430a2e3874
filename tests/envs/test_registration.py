"""Registration: the three ids, make and make_vec, and `make("envs:...")` without a prior import."""

from __future__ import annotations

import sys

import gymnasium
import pytest

import envs


@pytest.mark.parametrize("env_id", envs.IDS)
def test_ids_registered_with_entry_points(env_id):
    spec = gymnasium.spec(env_id)
    assert spec.entry_point == "envs.gym_env:ClutchEnv"
    assert spec.vector_entry_point == "envs.vector:ClutchVectorEnv"
    assert spec.max_episode_steps == envs.MAX_EPISODE_STEPS


def test_make_with_module_prefix_imports_envs(monkeypatch):
    # forget the registration and the module: "envs:" must import it and register again
    for env_id in envs.IDS:
        monkeypatch.delitem(gymnasium.registry, env_id)
    saved = {k: v for k, v in sys.modules.items() if k == "envs" or k.startswith("envs.")}
    for k in saved:
        monkeypatch.delitem(sys.modules, k)
    env = gymnasium.make("envs:epcjax/ClutchM2-v0")
    assert env.spec.id == "epcjax/ClutchM2-v0"
    assert env.spec.max_episode_steps == envs.MAX_EPISODE_STEPS
    assert "epcjax/ClutchM0-v0" in gymnasium.registry
    env.close()


def test_make_vec_returns_the_vmapped_vector_env():
    from envs.vector import ClutchVectorEnv

    venv = gymnasium.make_vec("epcjax/ClutchM1-v0", num_envs=3, vectorization_mode="vector_entry_point", action="discrete")
    assert isinstance(venv.unwrapped, ClutchVectorEnv)
    assert venv.num_envs == 3
    assert venv.single_action_space.n == 7
    assert venv.observation_space.shape == (3, venv.unwrapped.core.obs_dim)
    assert int(venv.unwrapped.params.max_steps) == envs.MAX_EPISODE_STEPS  # make_vec passes max_episode_steps


def test_bad_arguments_name_the_allowed_values():
    from envs.gym_env import ClutchEnv

    with pytest.raises(ValueError, match="allowed: \\('sigma',\\)"):
        ClutchEnv(model="m2", action="duty")
    with pytest.raises(ValueError, match="model must be one of"):
        ClutchEnv(model="m3")
    with pytest.raises(TypeError, match="unknown keyword"):
        ClutchEnv(model="m1", colour="red")
    with pytest.raises(ValueError, match="randomize must lie in \\[0, 1\\]"):
        ClutchEnv(model="m1", randomize=2.0)
    with pytest.raises(ValueError, match="reference must be one of"):
        ClutchEnv(model="m1", reference="sinus")


def test_importing_epcjax_stays_light():
    import subprocess

    code = "import epcjax, sys; bad = [m for m in ('rejax', 'gymnax', 'flax', 'torch', 'envs') if m in sys.modules]; print(bad)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]", out


def test_importing_epcjax_alone_registers_the_ids():
    import subprocess

    code = ("import epcjax, gymnasium, sys; print(sorted(i for i in gymnasium.registry if i.startswith('epcjax/')), "
            "'envs' in sys.modules); env = gymnasium.make('epcjax/ClutchM2-v0'); print(type(env.unwrapped).__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == f"{sorted(envs.IDS)} False"  # registered, and envs not imported by the registration
    assert out[1] == "ClutchEnv"  # make() imports envs through the string entry point

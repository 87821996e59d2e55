"""robosuite's Lift and Can as gymnasium environments (needs robosuite, see the README)."""

from __future__ import annotations

import importlib.util

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import oppo_sb.envs  # noqa: F401  (registers the ids)
from oppo_sb import OPPOError
from oppo_sb.envs import manipulation


def test_ids_are_registered_without_robosuite():
    for task in ("Lift", "Can"):
        assert gym.spec(f"oppo_sb/{task}-v0").max_episode_steps == manipulation.HORIZON


def test_missing_robosuite_names_the_install(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_robosuite(name, *args, **kwargs):
        if name == "robosuite":
            raise ImportError(name=name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_robosuite)
    with pytest.raises(OPPOError, match="--no-deps robosuite==1.5.2"):
        manipulation.import_robosuite()


needs_robosuite = pytest.mark.skipif(importlib.util.find_spec("robosuite") is None,
                                     reason="robosuite is an optional extra (see the README)")


@needs_robosuite
@pytest.mark.parametrize("task", ["Lift", "Can"])
def test_env_checker_spaces_and_seeding(task):
    size = manipulation.OBS_SIZES[task]
    env = gym.make(f"oppo_sb/{task}-v0")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == (size,) and env.action_space.shape == (7,)
    first, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    other, _ = env.reset(seed=4)
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, other)


@needs_robosuite
def test_horizon_truncates_and_success_is_reported():
    env = gym.make("oppo_sb/Lift-v0", max_episode_steps=30)
    env.reset(seed=0)
    truncations = []
    for _ in range(30):
        _, reward, terminated, truncated, info = env.step(np.zeros(7))
        assert not terminated and info["success"] is False and 0 <= reward <= 1
        truncations.append(truncated)
    assert truncations == [False] * 29 + [True]

"""Datasets recorded with Minari's own DataCollector (as a user records theirs), flat and Dict
observations: read as recorded, labelled, trained on and acted from."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv

from oppo_sb import OPPO, TrajectoryDataset, scripted_preferences
from oppo_sb.envs import PointGoalEnv
from oppo_sb.envs.toy import SKILLS, behaviour_action
from tests.conftest import TINY
from tests.test_spaces import SplitPoint

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning:minari")


def record(dataset_id: str, env: gym.Env, episodes: int) -> tuple[object, list[dict]]:
    """Roll the PointGoal behaviour policies through DataCollector; also return what was
    stepped (observations as the env gave them, actions, rewards) per episode."""
    from minari import DataCollector

    collector = DataCollector(env)
    rng = np.random.default_rng(0)
    stepped = []
    for k in range(episodes):
        obs, _ = collector.reset(seed=k)
        seen = {"obs": [obs], "actions": [], "rewards": []}
        done = False
        while not done:
            flat = obs if isinstance(obs, np.ndarray) else np.concatenate([obs["x"], obs["y"]])
            action = behaviour_action(SKILLS[k % 3], flat, rng)
            obs, reward, terminated, truncated, _ = collector.step(action)
            seen["obs"].append(obs)
            seen["actions"].append(action)
            seen["rewards"].append(reward)
            done = terminated or truncated
        stepped.append(seen)
    dataset = collector.create_dataset(dataset_id, description="PointGoal behaviour policies",
                                       author="test", author_email="test@example.org",
                                       code_permalink="-", algorithm_name="scripted")
    collector.close()
    return dataset, stepped


def test_a_data_collector_dataset_reads_as_recorded_and_trains(minari_store):
    recorded, stepped = record("test/pointgoal/recorded-v0", PointGoalEnv(), 12)
    data = TrajectoryDataset.from_minari("test/pointgoal/recorded-v0")
    assert list(data.lengths) == [len(s["actions"]) for s in stepped]
    first = stepped[0]
    np.testing.assert_allclose(data.observations[:40], np.array(first["obs"][:-1]))
    np.testing.assert_allclose(data.actions[:40], np.array(first["actions"]))
    np.testing.assert_allclose(data.rewards[:40], np.array(first["rewards"]), rtol=1e-6)
    labels = scripted_preferences(data, num_queries=40, segment_len=5, seed=0)
    labels.validate(data)
    model = OPPO(data.observation_space, data.action_space, TINY, seed=0, device="cpu")
    model.learn(recorded, labels, total_steps=10, log_interval=0)
    assert model.dataset_id == "test/pointgoal/recorded-v0" and model.num_timesteps == 10


def test_a_dict_observation_recording_trains_and_acts_on_its_env(minari_store):
    _, stepped = record("test/pointgoal/split-v0", SplitPoint(PointGoalEnv()), 12)
    data = TrajectoryDataset.from_minari("minari:test/pointgoal/split-v0")
    assert isinstance(data.observation_space, gym.spaces.Dict) and data.obs_dim == 2
    first = stepped[0]["obs"]
    np.testing.assert_allclose(data.observations[:40], np.array(
        [np.concatenate([o["x"], o["y"]]) for o in first[:-1]]))
    labels = scripted_preferences(data, num_queries=40, segment_len=5, seed=0)
    model = OPPO(data.observation_space, data.action_space, TINY, seed=0, device="cpu")
    model.learn(data, labels, total_steps=10, log_interval=0)
    mean, _ = evaluate_policy(model, DummyVecEnv([lambda: SplitPoint(PointGoalEnv())] * 2),
                              n_eval_episodes=2, warn=False)
    assert np.isfinite(mean)

"""PointGoal: a seconds-to-learn task whose preferred behaviour is known.

A point in the plane starts anywhere in [-1, 1]^2 and moves by ``0.1 * action`` each step;
the reward is minus its distance to the goal (0.6, 0.6). Episodes last 40 steps and end
truncated. ``behaviour_episodes`` mixes three behaviour policies: goal-seeking (good),
seeking the mirrored point (-0.6, -0.6) (bad) and uniform random, so a dataset holds both
what a teacher prefers and what it rejects.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from oppo_sb.data import TrajectoryDataset
from oppo_sb.minari_io import TASKS

GOAL = np.array([0.6, 0.6], dtype=np.float32)
HORIZON = 40
SKILLS = ("good", "bad", "random")


class PointGoalEnv(gym.Env[np.ndarray, np.ndarray]):
    """2-D point mass: observation (x, y), action (dx, dy) in [-1, 1]^2."""

    metadata = {"render_modes": []}  # noqa: RUF012  (gymnasium declares it so)

    def __init__(self, max_episode_steps: int = HORIZON) -> None:
        self.observation_space = gym.spaces.Box(-2.0, 2.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.max_episode_steps = max_episode_steps
        self._pos = np.zeros(2, np.float32)
        self._t = 0

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._pos = self.np_random.uniform(-1.0, 1.0, 2).astype(np.float32)
        self._t = 0
        return self._pos.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        move = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        self._pos = np.clip(self._pos + 0.1 * move, -2.0, 2.0).astype(np.float32)
        self._t += 1
        reward = -float(np.linalg.norm(self._pos - GOAL))
        return self._pos.copy(), reward, False, self._t >= self.max_episode_steps, {}


def behaviour_action(skill: str, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    if skill == "random":
        return rng.uniform(-1.0, 1.0, 2).astype(np.float32)
    target = GOAL if skill == "good" else -GOAL
    direction = 3.0 * (target - obs) + rng.normal(0.0, 0.3, 2)
    return np.clip(direction, -1.0, 1.0).astype(np.float32)


def behaviour_episodes(n_episodes: int = 150, seed: int = 0) -> dict[str, list[np.ndarray]]:
    """Roll out the three behaviour policies in turn. Returns Minari-style lists: per
    episode ``observations`` (T+1, 2), ``actions`` (T, 2), ``rewards`` (T,) and ``skill``."""
    rng = np.random.default_rng(seed)
    env = PointGoalEnv()
    out: dict[str, list[Any]] = {"observations": [], "actions": [], "rewards": [], "skill": []}
    for k in range(n_episodes):
        skill = SKILLS[k % len(SKILLS)]
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        observations, actions, rewards = [obs], [], []
        done = False
        while not done:
            action = behaviour_action(skill, obs, rng)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            done = terminated or truncated
        out["observations"].append(np.array(observations))
        out["actions"].append(np.array(actions))
        out["rewards"].append(np.array(rewards, dtype=np.float32))
        out["skill"].append(skill)
    return out


def toy_dataset(n_episodes: int = 150, seed: int = 0) -> TrajectoryDataset:
    """The PointGoal behaviour episodes as an in-memory dataset (observations aligned)."""
    episodes = behaviour_episodes(n_episodes, seed)
    space = PointGoalEnv()
    return TrajectoryDataset([o[:-1] for o in episodes["observations"]], episodes["actions"],
                             episodes["rewards"], dataset_id="oppo-sb/pointgoal/mixed-v0",
                             observation_space=space.observation_space,
                             action_space=space.action_space,
                             env_spec=gym.spec("oppo_sb/PointGoal-v0"),
                             ref_scores=(TASKS["pointgoal"].random_score,
                                         TASKS["pointgoal"].expert_score))

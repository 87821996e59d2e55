"""Environments, wrappers and local dataset building for oppo-sb.

Importing this package registers ``oppo_sb/PointGoal-v0`` with gymnasium.
"""

import gymnasium as gym

if "oppo_sb/PointGoal-v0" not in gym.registry:
    gym.register("oppo_sb/PointGoal-v0", entry_point="oppo_sb.envs.toy:PointGoalEnv",
                 max_episode_steps=40)

from oppo_sb.envs.toy import PointGoalEnv, toy_dataset

__all__ = ["PointGoalEnv", "toy_dataset"]

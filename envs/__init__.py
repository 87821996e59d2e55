"""Environments, wrappers and local dataset building for oppo-sb.

Importing this package registers ``oppo_sb/PointGoal-v0`` and the robosuite tasks
``oppo_sb/Lift-v0`` / ``oppo_sb/Can-v0`` (making those needs robosuite) with gymnasium.
"""

import gymnasium as gym

from oppo_sb.envs import manipulation
from oppo_sb.envs.history import HistoryWrapper
from oppo_sb.envs.toy import PointGoalEnv, toy_dataset

if "oppo_sb/PointGoal-v0" not in gym.registry:
    gym.register("oppo_sb/PointGoal-v0", entry_point="oppo_sb.envs.toy:PointGoalEnv",
                 max_episode_steps=40)
manipulation.register()

__all__ = ["HistoryWrapper", "PointGoalEnv", "toy_dataset"]

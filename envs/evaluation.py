"""Evaluate any SB3-style predictor on a gymnasium env id with SB3's own ``evaluate_policy``."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from oppo_sb.errors import OPPOError


def make_vec_env(env_id: str, n_envs: int) -> Any:
    """``n_envs`` Monitor-wrapped copies of ``env_id`` in a DummyVecEnv (a clear one-line
    error when the env is not installed)."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from oppo_sb.envs.build import make_env

    make_env(env_id).close()
    return DummyVecEnv([lambda: Monitor(gym.make(env_id))] * n_envs)


def evaluate_returns(model: Any, env_id: str, episodes: int, seed: int,
                     n_envs: int = 4) -> np.ndarray:
    """Return of each of ``episodes`` episodes (deterministic actions, seeded envs)."""
    return evaluate_episodes(model, env_id, episodes, seed, n_envs)[0]


def evaluate_episodes(model: Any, env_id: str, episodes: int, seed: int, n_envs: int = 4
                      ) -> tuple[np.ndarray, np.ndarray | None]:
    """(returns, successes) of ``episodes`` episodes; successes are read from the final
    ``info["is_success"]`` (SB3's convention) and are None for envs that do not set it."""
    from stable_baselines3.common.evaluation import evaluate_policy

    venv = make_vec_env(env_id, min(episodes, n_envs))
    own = getattr(model, "action_space", None)
    if own is not None and (type(venv.action_space) is not type(own)
                            or venv.action_space.shape != own.shape):
        venv.close()
        raise OPPOError(f"{env_id} takes actions {venv.action_space}, the model gives "
                        f"{own}; evaluate on the environment the model was trained for")
    venv.seed(seed)
    successes: list[bool] = []

    def record(local: dict[str, Any], _: dict[str, Any]) -> None:
        if local["done"] and "is_success" in local["info"]:
            successes.append(bool(local["info"]["is_success"]))

    returns, _ = evaluate_policy(model, venv, n_eval_episodes=episodes,
                                 return_episode_rewards=True, callback=record)
    venv.close()
    rate = np.asarray(successes[:episodes], dtype=bool) if successes else None
    return np.asarray(returns, dtype=np.float64), rate

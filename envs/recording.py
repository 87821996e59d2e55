"""Write recorded episodes as a Minari dataset (through ``create_dataset_from_buffers``)."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec

from oppo_sb.errors import OPPOError


class _Described(gym.Env[np.ndarray, np.ndarray]):
    """Stands in for an env Minari should record but not build (its spec and spaces)."""

    def __init__(self, spec: EnvSpec, observation_space: gym.spaces.Space[Any],
                 action_space: gym.spaces.Space[Any]) -> None:
        self.spec = spec
        self.observation_space = observation_space
        self.action_space = action_space


def check_new_id(*dataset_ids: str) -> None:
    """Refuse ids the local Minari store already holds (call it before costly work)."""
    import minari

    taken = [i for i in dataset_ids if i in minari.list_local_datasets()]
    if taken:
        names = ", ".join(repr(i) for i in taken)
        raise OPPOError(f"dataset {names} already exists locally; delete it with "
                        f"'minari delete {' '.join(taken)}' or choose another id")


def write_minari(dataset_id: str, observations: Sequence[np.ndarray],
                 actions: Sequence[np.ndarray], rewards: Sequence[np.ndarray],
                 env: Any, terminations: Sequence[np.ndarray] | None = None,
                 spaces: tuple[gym.spaces.Space[Any], gym.spaces.Space[Any]] | None = None,
                 **metadata: Any) -> Any:
    """Store episodes as a local Minari dataset and return it.

    :param observations: per episode (T+1, S), the reset observation first (Minari's layout)
    :param actions: per episode (T, A)
    :param rewards: per episode (T,)
    :param env: env id, ``EnvSpec`` or env (recorded so ``recover_environment`` works)
    :param terminations: per episode (T,) bool; default: never terminated, truncated at the end
    :param spaces: (observation, action) spaces; given with an env id, the env is recorded
        by its registered spec without being built (its dependencies may be absent)
    :param metadata: passed to ``minari.create_dataset_from_buffers`` (ref scores, author...)
    """
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    check_new_id(dataset_id)
    buffers = []
    for k, (obs, act, rew) in enumerate(zip(observations, actions, rewards, strict=True)):
        steps = len(act)
        if len(obs) != steps + 1 or len(rew) != steps:
            raise OPPOError(f"episode {k}: need T+1 observations and T rewards for T actions")
        term = np.zeros(steps, bool) if terminations is None else np.asarray(terminations[k])
        trunc = np.zeros(steps, bool)
        if not term[-1]:
            trunc[-1] = True
        buffers.append(EpisodeBuffer(
            id=k, observations=np.asarray(obs, np.float32), actions=np.asarray(act, np.float32),
            rewards=np.asarray(rew, np.float64).tolist(), terminations=term.tolist(),
            truncations=trunc.tolist()))
    if spaces is not None and isinstance(env, (str, EnvSpec)):
        env = _Described(gym.spec(env) if isinstance(env, str) else env, *spaces)
    with warnings.catch_warnings():
        # Minari recommends author, permalink and eval env; their absence is not an error.
        warnings.filterwarnings("ignore", message=".* is set to None", category=UserWarning)
        return minari.create_dataset_from_buffers(dataset_id, buffers, env=env, **metadata)

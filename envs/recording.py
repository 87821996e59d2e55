"""Write recorded episodes as a Minari dataset (through ``create_dataset_from_buffers``)."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from oppo_sb.errors import OPPOError


def write_minari(dataset_id: str, observations: Sequence[np.ndarray],
                 actions: Sequence[np.ndarray], rewards: Sequence[np.ndarray],
                 env: Any, terminations: Sequence[np.ndarray] | None = None,
                 **metadata: Any) -> Any:
    """Store episodes as a local Minari dataset and return it.

    :param observations: per episode (T+1, S), the reset observation first (Minari's layout)
    :param actions: per episode (T, A)
    :param rewards: per episode (T,)
    :param env: env id, ``EnvSpec`` or env (recorded so ``recover_environment`` works)
    :param terminations: per episode (T,) bool; default: never terminated, truncated at the end
    :param metadata: passed to ``minari.create_dataset_from_buffers`` (ref scores, author...)
    """
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    if dataset_id in minari.list_local_datasets():
        raise OPPOError(f"dataset {dataset_id!r} already exists locally; delete it with "
                        f"'minari delete {dataset_id}' or choose another id")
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
    with warnings.catch_warnings():
        # Minari recommends author, permalink and eval env; their absence is not an error.
        warnings.filterwarnings("ignore", message=".* is set to None", category=UserWarning)
        return minari.create_dataset_from_buffers(dataset_id, buffers, env=env, **metadata)

"""HistoryWrapper: the K-step context inside the observation, for stateless ``predict``."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from oppo_sb.errors import OPPOError
from oppo_sb.history import ContextBuffer
from oppo_sb.spaces import flat_box, flatten, is_flat


class HistoryWrapper(gym.Wrapper[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray],
                     gym.utils.RecordConstructorArgs):
    """Observations become ``{"observation": (K, S), "action": (K, A), "timestep": (K,),
    "mask": (K,)}`` holding the last K steps, newest last; ``mask`` marks real steps. The
    newest step's action is zero (it is yet to be chosen). ``OPPO.predict`` reads this form
    without a ``state``, so ``evaluate_policy`` and any VecEnv work unchanged.

    :param env: an env with a flat Box action space; structured observations (a Dict, as
        in Minari's mazes) are kept flattened, as ``OPPO`` reads them
    :param context_len: K, the model's ``config.context_len``
    """

    def __init__(self, env: gym.Env[Any, np.ndarray], context_len: int = 20) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, context_len=context_len)
        gym.Wrapper.__init__(self, env)
        act_space = env.action_space
        if not is_flat(act_space):
            raise OPPOError(f"HistoryWrapper needs a flat Box action space, got {act_space}")
        if context_len < 1:
            raise OPPOError(f"context_len must be >= 1, got {context_len}")
        self._structured = None if is_flat(env.observation_space) else env.observation_space
        obs_space = flat_box(env.observation_space)
        assert isinstance(act_space, gym.spaces.Box)
        self.context_len = context_len
        self.observation_space = ContextBuffer.observation_space(  # type: ignore[assignment]
            obs_space, act_space, context_len)
        self._buffer = ContextBuffer.empty(1, context_len, obs_space.shape[0],
                                           act_space.shape[0])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._buffer.clear(np.ones(1, dtype=bool))
        self._buffer.push(self._flat(obs))
        return self._buffer.as_observation(), info

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], Any, bool, bool,
                                                dict[str, Any]]:
        self._buffer.record(np.asarray(action, dtype=np.float32).reshape(1, -1))
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._buffer.push(self._flat(obs))
        return self._buffer.as_observation(), reward, terminated, truncated, info

    def _flat(self, obs: Any) -> np.ndarray:
        if self._structured is None:
            return np.asarray(obs, dtype=np.float32)[None]
        return flatten(self._structured, obs, batched=False)[0]

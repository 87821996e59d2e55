"""The rolling K-step context buffer behind ``OPPO.predict``'s ``state`` and ``HistoryWrapper``.

Each row (one env) keeps the last K observations, actions and timesteps right-aligned: the
newest step sits in slot K-1 and older steps shift left. ``lengths`` counts the steps seen
since the row was last cleared, so slot k is real iff ``k >= K - min(length, K)``.

The buffer owns both forms the history travels in: ``predict``'s ``state`` tuple
(:meth:`as_state` / :meth:`from_state`) and ``HistoryWrapper``'s dict observation
(:meth:`as_observation` / :meth:`from_observation`, space :meth:`observation_space`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from oppo_sb.errors import OPPOError

HISTORY_KEYS = ("observation", "action", "timestep", "mask")
"""Keys of the dict observation: (K, S), (K, A), (K,) and (K,) arrays (a leading N batched)."""


@dataclass
class ContextBuffer:
    """observations (N,K,S), actions (N,K,A), timesteps (N,K) int64, lengths (N,) int64."""

    observations: np.ndarray
    actions: np.ndarray
    timesteps: np.ndarray
    lengths: np.ndarray

    @classmethod
    def empty(cls, n_envs: int, context_len: int, obs_dim: int, act_dim: int) -> ContextBuffer:
        return cls(np.zeros((n_envs, context_len, obs_dim), np.float32),
                   np.zeros((n_envs, context_len, act_dim), np.float32),
                   np.zeros((n_envs, context_len), np.int64),
                   np.zeros(n_envs, np.int64))

    @classmethod
    def from_state(cls, state: tuple[np.ndarray, ...]) -> ContextBuffer:
        """A private copy of a ``predict`` state, so the caller's arrays are never changed."""
        try:
            with np.errstate(over="ignore", invalid="ignore"):  # out-of-range values: refused
                observations, actions, timesteps, lengths = (np.array(a, dtype=t) for a, t in zip(
                    state, (np.float32, np.float32, np.int64, np.int64), strict=True))
        except (TypeError, ValueError, OverflowError):
            raise OPPOError("state must be the 4 arrays a previous predict call returned "
                            "(observations, actions, timesteps, lengths); pass state=None to "
                            "start afresh") from None
        n, k = observations.shape[:2] if observations.ndim == 3 else (-1, -1)
        if actions.ndim != 3 or actions.shape[:2] != (n, k) or timesteps.shape != (n, k) \
                or lengths.shape != (n,) or (lengths < 0).any():
            raise OPPOError("state arrays disagree in shape (observations (N, K, S), actions "
                            "(N, K, A), timesteps (N, K), lengths (N,) >= 0); pass the state "
                            "predict returned, or state=None")
        return cls(observations, actions, timesteps, lengths)

    @staticmethod
    def observation_space(obs_space: gym.spaces.Box, act_space: gym.spaces.Box,
                          context_len: int) -> gym.spaces.Dict:
        """The dict observation's space; padded slots hold zeros, so zero lies in bounds."""

        def stacked(space: gym.spaces.Box) -> gym.spaces.Box:
            low = np.minimum(np.tile(space.low, (context_len, 1)), 0)
            high = np.maximum(np.tile(space.high, (context_len, 1)), 0)
            return gym.spaces.Box(low.astype(np.float32), high.astype(np.float32),
                                  dtype=np.float32)

        return gym.spaces.Dict({
            "observation": stacked(obs_space), "action": stacked(act_space),
            "timestep": gym.spaces.Box(0, np.iinfo(np.int64).max, (context_len,), np.int64),
            "mask": gym.spaces.MultiBinary(context_len)})

    @staticmethod
    def step_space(space: gym.spaces.Space[Any]) -> gym.spaces.Space[Any]:
        """The per-step observation space behind a dict observation space (else ``space``)."""
        if isinstance(space, gym.spaces.Dict) and set(HISTORY_KEYS) <= set(space.spaces):
            inner = space.spaces["observation"]
            assert isinstance(inner, gym.spaces.Box)
            return gym.spaces.Box(inner.low[-1], inner.high[-1], inner.shape[1:],
                                  inner.dtype.type)
        return space

    def as_observation(self, row: int = 0) -> dict[str, np.ndarray]:
        """Row ``row`` as the dict observation (copies)."""
        return {"observation": self.observations[row].copy(),
                "action": self.actions[row].copy(), "timestep": self.timesteps[row].copy(),
                "mask": self.mask[row].astype(np.int8)}

    @classmethod
    def from_observation(cls, observation: Mapping[str, Any], context_len: int, obs_dim: int,
                         act_dim: int) -> tuple[ContextBuffer, bool]:
        """A buffer from a dict observation, single (K, ...) or batched (N, K, ...); also
        says whether it was single. Its mask must mark the newest steps, as the wrapper's."""
        missing = [k for k in HISTORY_KEYS if k not in observation]
        if missing:
            raise OPPOError(f"a dict observation must come from HistoryWrapper (keys "
                            f"{', '.join(HISTORY_KEYS)}); missing {', '.join(missing)}")
        K = context_len
        bad = OPPOError(f"a HistoryWrapper observation holds (K, S), (K, A), (K,), (K,) arrays "
                        f"of numbers with K={K}, S={obs_dim}, A={act_dim}")
        try:
            obs = np.array(observation["observation"], dtype=np.float32)
        except (TypeError, ValueError):
            raise bad from None
        single = obs.ndim == 2
        if obs.shape[-2:] != (K, obs_dim):
            raise OPPOError(f"HistoryWrapper observation has shape {obs.shape}; the model "
                            f"expects (..., {K}, {obs_dim}): use context_len={K}")
        obs = obs.reshape(-1, K, obs_dim)
        n = len(obs)
        try:
            actions = np.array(observation["action"], dtype=np.float32).reshape(n, K, act_dim)
            timesteps = np.array(observation["timestep"], dtype=np.int64).reshape(n, K)
            mask = np.array(observation["mask"]).astype(bool).reshape(n, K)
        except (TypeError, ValueError, OverflowError):
            raise bad from None
        lengths = mask.sum(-1).astype(np.int64)
        buffer = cls(obs, actions, timesteps, lengths)
        if not np.array_equal(buffer.mask, mask):
            raise OPPOError("a HistoryWrapper mask marks the newest steps (zeros, then ones); "
                            "this one has gaps")
        return buffer, single

    def copy(self) -> ContextBuffer:
        return ContextBuffer(*(a.copy() for a in self.as_state()))

    def as_state(self) -> tuple[np.ndarray, ...]:
        return self.observations, self.actions, self.timesteps, self.lengths

    @property
    def context_len(self) -> int:
        return int(self.observations.shape[1])

    @property
    def mask(self) -> np.ndarray:
        """(N, K) bool: True on slots that hold a real step."""
        filled = np.minimum(self.lengths, self.context_len)
        return np.arange(self.context_len)[None, :] >= (self.context_len - filled)[:, None]

    def clear(self, rows: np.ndarray) -> None:
        """Forget the history of rows where ``rows`` (N,) bool is set."""
        if not rows.any():
            return
        self.observations[rows] = 0.0
        self.actions[rows] = 0.0
        self.timesteps[rows] = 0
        self.lengths[rows] = 0

    def push(self, observations: np.ndarray) -> None:
        """Start a new step in every row with its observation (N, S); its action is zero
        until :meth:`record` fills it."""
        self.observations[:, :-1] = self.observations[:, 1:]
        self.actions[:, :-1] = self.actions[:, 1:]
        self.timesteps[:, :-1] = self.timesteps[:, 1:]
        self.observations[:, -1] = observations
        self.actions[:, -1] = 0.0
        self.timesteps[:, -1] = self.lengths
        self.lengths += 1

    def record(self, actions: np.ndarray) -> None:
        """Store the actions (N, A) taken at the newest step."""
        self.actions[:, -1] = actions

"""The rolling K-step context buffer behind ``OPPO.predict``'s ``state`` and ``HistoryWrapper``.

Each row (one env) keeps the last K observations, actions and timesteps right-aligned: the
newest step sits in slot K-1 and older steps shift left. ``lengths`` counts the steps seen
since the row was last cleared, so slot k is real iff ``k >= K - min(length, K)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oppo_sb.errors import OPPOError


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

    def copy(self) -> ContextBuffer:
        return ContextBuffer.from_state(self.as_state())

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

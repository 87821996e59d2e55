"""Trajectory data: episodes as arrays, window and segment sampling (Minari: oppo_sb.minari_io).

Episodes are stored concatenated (one array per field plus offsets) so a 1M-step dataset
costs only its raw size. Rewards are kept for scripted teachers and evaluation; nothing in
training reads them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from oppo_sb.errors import OPPOError


@dataclass
class Batch:
    """Left-padded segments. states (B,T,S), actions (B,T,A), timesteps (B,T), mask (B,T)."""

    states: np.ndarray
    actions: np.ndarray
    timesteps: np.ndarray
    mask: np.ndarray


class TrajectoryDataset:
    """Episodes of (observation, action[, reward]) with stable episode ids.

    :param observations: one (T_e, S) array per episode, aligned with its actions
    :param actions: one (T_e, A) array per episode
    :param rewards: optional (T_e,) arrays (teachers and scores only, never training)
    :param episode_ids: stable ids (Minari's ``EpisodeData.id``); default 0..n-1
    :param dataset_id: the Minari id the data came from, if any
    :param observation_space: defaults to an unbounded Box of the observation size
    :param action_space: defaults to a Box spanning the observed actions
    :param whole: (episodes, steps) of the whole dataset these episodes were taken from (a
        Minari ``filter_episodes`` or ``split_dataset`` part), which preference sets record;
        default: these episodes are the whole dataset
    """

    def __init__(self, observations: Sequence[np.ndarray], actions: Sequence[np.ndarray],
                 rewards: Sequence[np.ndarray] | None = None,
                 episode_ids: Sequence[int] | None = None, dataset_id: str | None = None,
                 observation_space: gym.spaces.Space[Any] | None = None,
                 action_space: gym.spaces.Space[Any] | None = None,
                 env_spec: Any = None, ref_scores: tuple[float, float] | None = None,
                 whole: tuple[int, int] | None = None) -> None:
        if len(observations) == 0:
            raise OPPOError("the dataset has no episodes; give at least one episode")
        if len(observations) != len(actions):
            raise OPPOError(f"{len(observations)} observation arrays but {len(actions)} action "
                            "arrays; give one of each per episode")
        ids = np.arange(len(observations)) if episode_ids is None else np.asarray(episode_ids)
        if len(ids) != len(observations) or len(np.unique(ids)) != len(ids):
            raise OPPOError("episode_ids must be unique, one per episode")
        obs_list, act_list, rew_list = [], [], []
        for k, (o, a) in enumerate(zip(observations, actions, strict=True)):
            o = np.asarray(o, dtype=np.float32)
            a = np.asarray(a, dtype=np.float32)
            if o.ndim == 1:
                o = o[:, None]
            if a.ndim == 1:
                a = a[:, None]
            if len(a) == 0:
                raise OPPOError(f"episode {ids[k]} has no actions; drop empty episodes")
            if len(o) != len(a):
                raise OPPOError(f"episode {ids[k]} has {len(o)} observations but {len(a)} "
                                "actions; align them (Minari stores T+1 observations: use "
                                "TrajectoryDataset.from_minari)")
            obs_list.append(o)
            act_list.append(a)
            if rewards is not None:
                r = np.asarray(rewards[k], dtype=np.float32).reshape(-1)
                if len(r) != len(a):
                    raise OPPOError(f"episode {ids[k]} has {len(r)} rewards but {len(a)} actions")
                rew_list.append(r)
        dims = {(o.shape[1], a.shape[1]) for o, a in zip(obs_list, act_list, strict=True)}
        if len(dims) != 1:
            raise OPPOError(f"episodes disagree on observation/action sizes: {sorted(dims)}")
        self.lengths = np.array([len(a) for a in act_list], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)
        self.observations = np.concatenate(obs_list)
        self.actions = np.concatenate(act_list)
        self.rewards = np.concatenate(rew_list) if rewards is not None else None
        self.episode_ids = ids.astype(np.int64)
        self.dataset_id = dataset_id
        self.env_spec = env_spec
        self.ref_scores = ref_scores
        """(ref_min_score, ref_max_score) for normalised scores, when known."""
        for name, values in (("observations", self.observations), ("actions", self.actions),
                             ("rewards", self.rewards)):
            if values is not None and not np.isfinite(values).all():
                bad = int(np.nonzero(~np.isfinite(values.reshape(len(values), -1)).all(1))[0][0])
                episode = int(np.searchsorted(self.offsets, bad, side="right") - 1)
                step = bad - self.offsets[episode]
                raise OPPOError(f"{name} contain NaN or inf (episode id "
                                f"{self.episode_ids[episode]}, step {step}); "
                                "clean or drop that episode")
        obs_dim, act_dim = self.observations.shape[1], self.actions.shape[1]
        self.observation_space = observation_space or gym.spaces.Box(
            -np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = action_space or gym.spaces.Box(
            self.actions.min(0), self.actions.max(0), (act_dim,), np.float32)
        self._id_order = np.argsort(self.episode_ids)
        self._sorted_ids = self.episode_ids[self._id_order]
        own = (self.num_episodes, self.num_steps)
        self.whole = own if whole is None else (int(whole[0]), int(whole[1]))
        """(episodes, steps) of the whole dataset: these episodes' own unless they are part
        of a larger one (:attr:`is_part`)."""

    @property
    def is_part(self) -> bool:
        """Whether these episodes are part of a larger dataset (a Minari filter or split)."""
        return self.whole != (self.num_episodes, self.num_steps)

    @classmethod
    def from_minari(cls, dataset: Any) -> TrajectoryDataset:
        """Read a ``minari.MinariDataset`` or a Minari id (``"mujoco/hopper/medium-v0"``, an
        alias such as ``"hopper-medium"``; local store first, then Minari's download)."""
        from oppo_sb.minari_io import as_trajectory_dataset

        return as_trajectory_dataset(dataset)

    @property
    def num_episodes(self) -> int:
        return len(self.lengths)

    @property
    def num_steps(self) -> int:
        return int(self.offsets[-1])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    def position(self, episode_id: int) -> int:
        """Positional index of a stable episode id."""
        positions, found = self.lookup(np.array([episode_id]))
        if not found[0]:
            raise OPPOError(f"episode id {episode_id} is not in the dataset")
        return int(positions[0])

    def lookup(self, episode_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positional indices of stable episode ids, and which of the ids exist."""
        ids = np.asarray(episode_ids, dtype=np.int64)
        slot = np.clip(np.searchsorted(self._sorted_ids, ids), 0, len(self._sorted_ids) - 1)
        return self._id_order[slot], self._sorted_ids[slot] == ids

    def episode_returns(self) -> np.ndarray:
        if self.rewards is None:
            raise OPPOError("the dataset has no rewards")
        return np.add.reduceat(self.rewards, self.offsets[:-1])

    def state_stats(self) -> tuple[np.ndarray, np.ndarray]:
        mean = self.observations.mean(0, dtype=np.float64)
        std = self.observations.std(0, dtype=np.float64)
        return mean.astype(np.float32), np.maximum(std, 1e-6).astype(np.float32)

    def gather(self, positions: np.ndarray, starts: np.ndarray, lengths: np.ndarray,
               width: int | None = None) -> Batch:
        """Segments ``[start, start + length)`` of episodes at ``positions``, left-padded to
        ``width`` (default: the longest)."""
        positions = np.asarray(positions, dtype=np.int64)
        starts = np.asarray(starts, dtype=np.int64)
        lengths = np.asarray(lengths, dtype=np.int64)
        width = int(lengths.max()) if width is None else width
        rel = np.arange(width)[None, :] - (width - lengths)[:, None]  # <0 is padding
        mask = rel >= 0
        steps = starts[:, None] + np.maximum(rel, 0)
        flat = self.offsets[positions][:, None] + steps
        states = self.observations[flat]
        actions = self.actions[flat]
        states[~mask] = 0.0
        actions[~mask] = 0.0
        return Batch(states, actions, np.where(mask, steps, 0), mask)

    def extreme_segments(self, length: int) -> tuple[Batch, Batch]:
        """The highest- and lowest-return segments of ``length`` steps (the paper's z_high /
        z_low experiment embeds these)."""
        if self.rewards is None:
            raise OPPOError("finding the best and worst segments needs a dataset with rewards")
        eligible = np.nonzero(self.lengths >= length)[0]
        if eligible.size == 0:
            raise OPPOError(f"no episode has {length} steps; choose a shorter segment")
        counts = self.lengths[eligible] - length + 1
        positions = np.repeat(eligible, counts)
        starts = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        sums = self.segment_returns(positions, starts, np.full_like(positions, length))
        picks = (int(sums.argmax()), int(sums.argmin()))
        return tuple(  # type: ignore[return-value]
            self.gather(positions[[k]], starts[[k]], np.array([length])) for k in picks)

    def extreme_episodes(self) -> tuple[int, int]:
        """Positions of the highest- and lowest-return episodes (the paper's best and worst
        trajectories)."""
        returns = self.episode_returns()
        return int(returns.argmax()), int(returns.argmin())

    def window_index(self, rng: np.random.Generator, batch_size: int, context_len: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions, starts, lengths) of windows of up to K steps ending at a uniformly drawn
        step, so episodes are drawn in proportion to their length."""
        ends = rng.integers(0, self.num_steps, size=batch_size)
        positions = np.searchsorted(self.offsets, ends, side="right") - 1
        end_steps = ends - self.offsets[positions]
        starts = np.maximum(end_steps - context_len + 1, 0)
        return positions, starts, end_steps - starts + 1

    def partner_windows(self, rng: np.random.Generator, positions: np.ndarray,
                        starts: np.ndarray, lengths: np.ndarray, context_len: int
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each window of :meth:`window_index`, another window of K steps (at most) from
        the same episode, ending at a uniformly drawn step of those whose window shares no
        step with it; in an episode too short for one, any other window of it (a one-step
        episode: the same one)."""
        ends = starts + lengths - 1
        steps = self.lengths[positions]
        before = np.maximum(ends - context_len + 1, 0)  # ends 0 .. end - K
        after = np.maximum(steps - ends - context_len, 0)  # ends end + K .. steps - 1
        disjoint = before + after
        draw = rng.random(len(positions))
        pick = (draw * disjoint).astype(np.int64)
        other = np.where(pick < before, pick, ends + context_len + pick - before)
        short = disjoint == 0
        pick = (draw * np.maximum(steps - 1, 1)).astype(np.int64)  # any end but its own
        other = np.where(short, np.where(pick < ends, pick, pick + 1), other)
        other = np.minimum(other, steps - 1)
        other_starts = np.maximum(other - context_len + 1, 0)
        return positions, other_starts, other - other_starts + 1

    def sample_windows(self, rng: np.random.Generator, batch_size: int, context_len: int) -> Batch:
        """Windows from :meth:`window_index`, left-padded to K steps."""
        return self.gather(*self.window_index(rng, batch_size, context_len), context_len)

    def segment_returns(self, positions: np.ndarray, starts: np.ndarray,
                        lengths: np.ndarray) -> np.ndarray:
        """Sum of rewards of each segment ``[start, start + length)``."""
        if self.rewards is None:
            raise OPPOError("segment returns need a dataset with rewards")
        cumulative = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
        first = self.offsets[positions] + starts
        return cumulative[first + lengths] - cumulative[first]

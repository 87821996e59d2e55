"""A Bradley-Terry reward model: step one of the two-step baseline.

``r_psi(s, a)`` is an MLP; a segment's predicted return is the sum of ``r_psi`` over its
steps, and ``P(j preferred over i) = sigmoid(R_j - R_i)`` is fitted to the labels ``y`` by
cross-entropy (ties, ``y = 0.5``, pull both returns together). :meth:`RewardModel.relabel`
writes a copy of a Minari dataset whose rewards are the learned ones, so any offline RL
library can run step two on it.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from oppo_sb import __version__
from oppo_sb.data import TrajectoryDataset
from oppo_sb.device import resolve_device
from oppo_sb.errors import OPPOError
from oppo_sb.minari_io import (
    as_trajectory_dataset,
    episode_observations,
    load_minari,
    minari_env_spec,
    minari_ref_scores,
    write_minari,
)
from oppo_sb.preferences import PreferenceSet, as_preference_set
from oppo_sb.save_util import Field, apply_fields, dump_fields, read_declared, write_model

if TYPE_CHECKING:
    from oppo_sb.save_util import ModelTarget

SCALINGS = ("minmax", "standard", "none")
FILE_FIELDS = (
    Field("observation_dim", "dim"), Field("action_dim", "dim"), Field("hidden", "widths"),
    Field("seed", "seed"), Field("state_mean", "numbers", size="observation_dim"),
    Field("state_std", "positive", size="observation_dim"), Field("dataset_id", "text"),
    Field("metrics", "mapping"))
"""What a reward model file's ``data`` holds besides its format version."""
CONSTRUCTOR_FIELDS = ("observation_dim", "action_dim", "hidden", "seed")


class RewardModel:
    """``r_psi(s, a)`` learned from segment preferences.

    :param observation_dim: size of a (flat) observation
    :param action_dim: size of an action
    :param hidden: widths of the hidden layers (Preference Transformer's Markovian reward
        baseline uses three of 256)
    :param seed: seeds the initial weights and the batch sampling
    :param device: ``cpu``, ``cuda`` or ``auto``
    """

    def __init__(self, observation_dim: int, action_dim: int,
                 hidden: Sequence[int] = (256, 256, 256), seed: int = 0,
                 device: str = "auto") -> None:
        self.device = resolve_device(device)
        self.observation_dim, self.action_dim = int(observation_dim), int(action_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.seed = seed
        layers: list[nn.Module] = []
        width = self.observation_dim + self.action_dim
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            for h in self.hidden:
                layers += [nn.Linear(width, h), nn.ReLU()]
                width = h
            layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers).to(self.device)
        self.state_mean = np.zeros(self.observation_dim, np.float32)
        self.state_std = np.ones(self.observation_dim, np.float32)
        self.dataset_id: str | None = None
        self.metrics: dict[str, float] = {}

    @classmethod
    def for_dataset(cls, dataset: Any, **kwargs: Any) -> RewardModel:
        data = as_trajectory_dataset(dataset)
        return cls(data.obs_dim, data.act_dim, **kwargs)

    # ------------------------------------------------------------------------ the model
    def _rewards(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mean = torch.as_tensor(self.state_mean, device=self.device)
        std = torch.as_tensor(self.state_std, device=self.device)
        return self.net(torch.cat([(states - mean) / std, actions], -1)).squeeze(-1)

    def _segment_returns(self, data: TrajectoryDataset, prefs: PreferenceSet, rows: np.ndarray
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        out = []
        for batch in prefs.segments(data, rows):
            r = self._rewards(torch.as_tensor(batch.states, device=self.device),
                              torch.as_tensor(batch.actions, device=self.device))
            out.append((r * torch.as_tensor(batch.mask, device=self.device)).sum(-1))
        return out[0], out[1]

    def _loss_and_accuracy(self, data: TrajectoryDataset, prefs: PreferenceSet,
                           rows: np.ndarray) -> tuple[torch.Tensor, float]:
        r_i, r_j = self._segment_returns(data, prefs, rows)
        y = torch.as_tensor(prefs["y"][rows], dtype=torch.float32, device=self.device)
        loss = nn.functional.binary_cross_entropy_with_logits(r_j - r_i, y)
        decided = y != 0.5
        correct = ((r_j > r_i) == (y > 0.5)) & decided
        accuracy = float(correct.sum() / decided.sum()) if decided.any() else float("nan")
        return loss, accuracy

    def fit(self, dataset: Any, preferences: Any, steps: int = 2000, batch_size: int = 64,
            learning_rate: float = 3e-4, val_fraction: float = 0.1,
            progress: Callable[[int, dict[str, float]], None] | None = None
            ) -> dict[str, float]:
        """Fit to ``preferences`` (an ``oppo-prefs`` set) on ``dataset``; returns the final
        loss and the label accuracy on the training and held-out pairs (the ``split`` column,
        or a seeded ``val_fraction``)."""
        if steps < 1 or batch_size < 1:
            raise OPPOError("steps and batch_size must be >= 1")
        data = as_trajectory_dataset(dataset)
        prefs = as_preference_set(preferences)
        self._check_shapes(data)
        prefs.validate(data)
        prefs.require_preferences()
        train, val = prefs.train_val_split(val_fraction, self.seed)
        self.state_mean, self.state_std = data.state_stats()
        self.dataset_id = data.dataset_id
        optimizer = torch.optim.Adam(self.net.parameters(), lr=learning_rate)
        rng = np.random.default_rng(self.seed)
        self.net.train()
        for step in range(1, steps + 1):
            loss, accuracy = self._loss_and_accuracy(
                data, train, rng.integers(0, len(train), min(batch_size, len(train))))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if progress is not None and (step % 500 == 0 or step == steps):
                progress(step, {"loss": loss.item(), "accuracy": accuracy})
        self.net.eval()
        with torch.no_grad():
            metrics = {"train_accuracy": self._accuracy(data, train), "steps": float(steps)}
            if val is not None:
                metrics["val_accuracy"] = self._accuracy(data, val)
        self.metrics = metrics
        return metrics

    def accuracy(self, dataset: Any, preferences: Any) -> float:
        """Share of the decided pairs (y != 0.5) of ``preferences`` whose preferred segment
        has the higher learned return (held-out labels: the counterpart of
        ``oppo_sb.analysis.preference_ordering`` for OPPO's z*)."""
        data = as_trajectory_dataset(dataset)
        prefs = as_preference_set(preferences)
        self._check_shapes(data)
        prefs.validate(data)
        self.net.eval()
        with torch.no_grad():
            return self._accuracy(data, prefs)

    def _check_shapes(self, data: TrajectoryDataset) -> None:
        if (data.obs_dim, data.act_dim) != (self.observation_dim, self.action_dim):
            raise OPPOError(f"the dataset has {data.obs_dim}-d observations and {data.act_dim}-d "
                            f"actions, the reward model {self.observation_dim} and "
                            f"{self.action_dim}; build it with RewardModel.for_dataset")

    def _accuracy(self, data: TrajectoryDataset, prefs: PreferenceSet) -> float:
        rows = np.arange(len(prefs))
        weights, hits = 0.0, 0.0
        for chunk in np.array_split(rows, max(1, len(rows) // 1024)):
            _, accuracy = self._loss_and_accuracy(data, prefs, chunk)
            decided = float(np.sum(prefs["y"][chunk] != 0.5))
            if decided:
                weights, hits = weights + decided, hits + accuracy * decided
        return hits / weights if weights else float("nan")

    def predict(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Learned reward of each (observation, action) row, shape (N,)."""
        obs = np.asarray(observations, dtype=np.float32)
        act = np.asarray(actions, dtype=np.float32)
        if obs.ndim != 2 or act.ndim != 2 or len(obs) != len(act) \
                or obs.shape[1] != self.observation_dim or act.shape[1] != self.action_dim:
            raise OPPOError(f"predict needs observations (N, {self.observation_dim}) and actions "
                            f"(N, {self.action_dim}); got {obs.shape} and {act.shape}")
        self.net.eval()
        out = []
        with torch.no_grad():
            for start in range(0, len(obs), 65536):
                out.append(self._rewards(
                    torch.as_tensor(obs[start:start + 65536], device=self.device),
                    torch.as_tensor(act[start:start + 65536], device=self.device)).cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0, np.float32)

    # ------------------------------------------------------------------------ relabelling
    def relabel(self, dataset: Any, output_id: str | None = None, scale: str = "minmax") -> Any:
        """Write a copy of a Minari dataset (id or ``MinariDataset``) with learned rewards.

        :param output_id: the new dataset's id (default: ``<namespace>/<name>-rpsi-v0``)
        :param scale: ``minmax`` maps the rewards to [0, 1] over the dataset, ``standard``
            to zero mean and unit variance, ``none`` keeps them raw. Bradley-Terry rewards
            are only defined up to a constant, and where episodes terminate that constant
            matters: with negative rewards an agent learns to end episodes early, so the
            default keeps every reward non-negative.
        """

        if scale not in SCALINGS:
            raise OPPOError(f"unknown scale {scale!r}; choose one of {', '.join(SCALINGS)}")
        source = load_minari(dataset) if isinstance(dataset, str) else dataset
        if not hasattr(source, "iterate_episodes"):
            raise OPPOError("relabel needs a Minari dataset (an id or a MinariDataset)")
        output_id = output_id or relabelled_id(source.id)
        episodes = list(source.iterate_episodes())
        if not episodes:
            raise OPPOError(f"dataset {source.id!r} has no episodes")
        space = source.observation_space
        rewards = [self.predict(episode_observations(space, e)[:-1], np.asarray(e.actions))
                   for e in episodes]
        flat = np.concatenate(rewards)
        if scale == "minmax":
            low, span = flat.min(), max(float(flat.max() - flat.min()), 1e-8)
            rewards = [(r - low) / span for r in rewards]
        elif scale == "standard":
            mean, std = flat.mean(), max(float(flat.std()), 1e-8)
            rewards = [(r - mean) / std for r in rewards]
        meta = source.storage.metadata
        scores = minari_ref_scores(source)
        refs: dict[str, Any] = {} if scores is None else {
            "ref_min_score": scores[0], "ref_max_score": scores[1]}
        return write_minari(
            output_id, [e.observations for e in episodes],
            [np.asarray(e.actions) for e in episodes], rewards, env=minari_env_spec(source),
            spaces=(space, source.action_space),
            terminations=[np.asarray(e.terminations) for e in episodes],
            algorithm_name=meta.get("algorithm_name"), author="oppo-sb relabel",
            description=f"{source.id} with rewards from a Bradley-Terry reward model "
                        f"(oppo-sb {__version__}, scale={scale}, hidden={list(self.hidden)}, "
                        f"trained on {self.dataset_id}, metrics {self.metrics}). Scores are "
                        "still normalised with the true reference returns.", **refs)

    # ------------------------------------------------------------------------ model files
    def save(self, path: ModelTarget) -> Path | None:
        """Write a zip like :meth:`OPPO.save` (JSON + safetensors, no pickle), to a path or
        into an open binary file object."""
        data = {"oppo_sb_version": __version__, **dump_fields(self, FILE_FIELDS)}
        return write_model(path, data, dict(self.net.state_dict()), {}, kind="reward_model")

    @classmethod
    def load(cls, path: ModelTarget, device: str = "auto") -> RewardModel:
        values, weights, _, source = read_declared(path, FILE_FIELDS, kind="reward_model")
        model = cls(values["observation_dim"], values["action_dim"], values["hidden"],
                    values["seed"], device)
        apply_fields(model, values, FILE_FIELDS, skip=CONSTRUCTOR_FIELDS)
        try:
            model.net.load_state_dict(weights)
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise OPPOError(f"{source} does not match this oppo-sb's reward model layout "
                            f"({type(exc).__name__})") from None
        return model


def relabelled_id(dataset_id: str, tag: str = "rpsi") -> str:
    """``ns/name-v0`` -> ``ns/name-<tag>-v0`` (the default id of a relabelled copy)."""
    match = re.fullmatch(r"(.+)-v(\d+)", dataset_id)
    return f"{match.group(1) if match else dataset_id}-{tag}-v0"


def relabel_with_preferences(dataset: str, preferences: Any, output_id: str | None = None, *,
                             reward_model: RewardModel | None = None,
                             save_to: str | Path | None = None, replace: bool = False,
                             scale: str = "minmax", hidden: Sequence[int] = (256, 256, 256),
                             seed: int = 0, device: str = "auto",
                             **fit: Any) -> tuple[RewardModel, Any, dict[str, float]]:
    """The two-step baseline's first step: fit a Bradley-Terry reward model to
    ``preferences`` on the Minari dataset ``dataset`` (or use ``reward_model``), save it to
    ``save_to``, and write a copy of the dataset with the learned rewards as ``output_id``
    (default ``<namespace>/<name>-rpsi-v0``). An existing ``output_id`` is refused before any
    training, or with ``replace`` deleted once the new rewards are ready. ``fit`` goes to
    :meth:`RewardModel.fit`. Returns the model, the new MinariDataset and the fit's metrics
    (empty for a given model)."""
    from oppo_sb.minari_io import check_new_id, delete_local, read_minari

    source = load_minari(dataset)
    output_id = output_id or relabelled_id(source.id)
    if not replace:
        check_new_id(output_id)
    metrics: dict[str, float] = {}
    model = reward_model
    if model is None:
        data = read_minari(source)
        model = RewardModel.for_dataset(data, hidden=hidden, seed=seed, device=device)
        metrics = model.fit(data, preferences, **fit)
        if save_to is not None:
            model.save(save_to)
    if replace:
        delete_local(output_id)
    return model, model.relabel(source, output_id, scale=scale), metrics

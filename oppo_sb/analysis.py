"""What a trained model learned: where z* sits among the embeddings of dataset segments (the
paper's z-space picture) and how much the policy's actions depend on its context."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from oppo_sb.data import TrajectoryDataset
from oppo_sb.errors import OPPOError


@dataclass
class ZSpace:
    z: np.ndarray
    """(N, z_dim) embeddings of N dataset windows."""
    z_star: np.ndarray
    returns: np.ndarray
    """Each window's true return (zeros when the dataset has no rewards)."""
    distance: np.ndarray
    """Distance from z* to each window's embedding."""
    percentile: float
    """Share (in %) of windows whose mean distance to the other windows is below z*'s mean
    distance to them: low means z* is central among the data, high that it lies outside."""

    def near_return(self, fraction: float = 0.1) -> float:
        """Mean return of the windows nearest to z* (the closest ``fraction`` of them)."""
        near = self.distance <= np.quantile(self.distance, fraction)
        return float(self.returns[near].mean())


def _check_task(model: Any, data: TrajectoryDataset) -> None:
    """Another task's steps would fail deep in the encoder: say so in one line."""
    model._check_dataset(data, "inspect the model on a dataset of its task")


def z_space(model: Any, data: TrajectoryDataset, segments: int = 1000, seed: int = 0) -> ZSpace:
    """Embed ``segments`` random windows of ``context_len`` steps and place z* among them."""
    _check_task(model, data)
    length = model.config.context_len
    index = data.window_index(np.random.default_rng(seed), segments, length)
    z = model.encode(data.gather(*index, length))
    returns = data.segment_returns(*index) if data.rewards is not None else np.zeros(len(z))
    z_star = model.z_star.detach().cpu().numpy()
    distance = np.linalg.norm(z - z_star, axis=1)
    mean_dist = np.linalg.norm(z[:, None] - z[None], axis=-1).mean(1)
    percentile = float((mean_dist < distance.mean()).mean() * 100)
    return ZSpace(z, z_star, returns, distance, percentile)


@dataclass
class ContextUse:
    """Action error (MSE, per action dimension, over real steps) of the policy on dataset
    windows under three contexts. ``own`` close to ``shuffled`` means the policy hardly reads
    z, so no context (z* included) can steer it; ``own`` far below ``shuffled`` means it does."""

    own: float
    """Each window's own embedding: the training condition (hindsight information matching)."""
    shuffled: float
    """Another window's embedding."""
    episode: float
    """The embedding of another window of the same episode, sharing no step with it where
    the episode allows: near ``own``, z carries what the episode is like (which a context
    chosen once can supply); near ``shuffled``, what this window's actions were."""
    deployed: float
    """The deployment context (z* unless ``set_context`` chose another) for every window."""
    action_variance: float
    """The dataset actions' variance: the error of always answering their mean."""


def deployment_contexts(model: Any, data: TrajectoryDataset, windows: int = 1000,
                        seed: int = 0) -> dict[str, np.ndarray]:
    """Contexts to deploy besides z*, from ``windows`` random dataset windows' embeddings:
    ``z*-rescaled`` (z* scaled to their mean norm: the policy saw contexts of that size) and
    ``z-nearest`` (the embedding nearest to z*: a context the policy was trained on)."""
    _check_task(model, data)
    length = model.config.context_len
    z = model.encode(data.gather(*data.window_index(np.random.default_rng(seed), windows,
                                                    length), length))
    z_star = model.z_star.detach().cpu().numpy()
    norms = np.linalg.norm(z, axis=1)
    rescaled = z_star * norms.mean() / max(float(np.linalg.norm(z_star)), 1e-12)
    nearest = z[int(np.argmin(np.linalg.norm(z - z_star, axis=1)))]
    return {"z*-rescaled": rescaled.astype(np.float32), "z-nearest": nearest}


def context_use(model: Any, data: TrajectoryDataset, windows: int = 1000, seed: int = 0,
                chunk: int = 256) -> ContextUse:
    """Reconstruct the actions of ``windows`` random K-step windows with their own
    embedding, a shuffled one, another window's of the same episode and the deployment
    context (dropout off)."""
    import torch

    from oppo_sb.oppo import him_loss

    _check_task(model, data)
    rng = np.random.default_rng(seed)
    length = model.config.context_len
    index = data.window_index(rng, windows, length)
    batch = model._to_torch(data.gather(*index, length))
    own = model._encode_batch(batch, chunk)
    shuffled = own[torch.as_tensor(rng.permutation(len(own)), device=own.device)]
    partners = data.gather(*data.partner_windows(rng, *index, length), length)
    episode = model._encode_batch(model._to_torch(partners), chunk)
    deployed = torch.as_tensor(model.context, device=own.device).expand_as(own)
    model.policy.eval()

    @torch.no_grad()
    def error(z: torch.Tensor) -> float:
        total = 0.0
        for k in range(0, len(z), chunk):
            part = batch.rows(slice(k, k + chunk))
            predicted = model.policy(part.states, part.actions, z[k:k + chunk], part.timesteps,
                                     part.attention_mask)
            steps = float(part.mask.sum())
            total += steps * float(him_loss(predicted, part.actions, part.mask))
        return total / float(batch.mask.sum())

    actions = batch.actions[batch.mask]
    return ContextUse(error(own), error(shuffled), error(episode), error(deployed),
                      float(actions.var(0, unbiased=False).mean()))


@dataclass
class PreferenceOrdering:
    """How the preferences OPPO learned order labelled pairs: by distance to z*."""

    accuracy: float
    """Share of the decided pairs (y != 0.5) whose preferred segment's embedding is nearer
    to z* than the rejected one's (NaN when every pair ties)."""
    pairs: int
    ties: int
    """Pairs labelled y = 0.5, which no distance orders (left out of ``accuracy``)."""
    z_star_norm: float
    z_norm: float
    """Mean norm of the pairs' segment embeddings: z* far beyond it lies where the policy
    saw no context."""


def preference_ordering(model: Any, data: TrajectoryDataset, prefs: Any,
                        chunk: int = 512) -> PreferenceOrdering:
    """Score z* as a preference model on ``prefs`` (held-out labels: pairs it never trained
    on), the counterpart of a reward model's accuracy on the same pairs."""
    import torch

    from oppo_sb.oppo import _preference_accuracy
    from oppo_sb.preferences import as_preference_set

    _check_task(model, data)
    prefs = as_preference_set(prefs)
    prefs.validate(data)
    if len(prefs) == 0:
        raise OPPOError("the preference set is empty: nothing to order")
    z_star = model.z_star.detach()
    hits = decided = 0.0  # decided: pairs that are not ties
    norms = []
    for rows in np.array_split(np.arange(len(prefs)), max(1, len(prefs) // chunk)):
        z_pos, z_neg, weight = model._embedded_pairs(data, prefs, rows)
        count = float((weight > 0).sum())
        if count:
            hits += float(_preference_accuracy(z_star, z_pos, z_neg, weight)) * count
            decided += count
        norms.append(torch.cat([z_pos, z_neg]).norm(dim=-1).cpu().numpy())
    return PreferenceOrdering(hits / decided if decided else float("nan"), len(prefs),
                              len(prefs) - int(decided), float(z_star.norm()),
                              float(np.concatenate(norms).mean()))


def plot_z_space(space: ZSpace, path: str | os.PathLike[str], title: str | None = None) -> None:
    """Save a PCA picture of the embeddings, coloured by return, with z* as a star (PNG)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise OPPOError("plotting needs matplotlib: pip install 'oppo-sb[plot]'") from None
    centre = space.z.mean(0)
    _, _, vt = np.linalg.svd(space.z - centre, full_matrices=False)
    xy, star = (space.z - centre) @ vt[:2].T, (space.z_star - centre) @ vt[:2].T
    fig, ax = plt.subplots(figsize=(6, 5))
    points = ax.scatter(xy[:, 0], xy[:, 1], c=space.returns, s=8, cmap="viridis")
    ax.scatter(star[0], star[1], marker="*", s=300, c="red", edgecolors="black", label="z*")
    fig.colorbar(points, label="window return")
    ax.set_xlabel("PC 1")
    ax.set_ylabel("PC 2")
    if title:
        ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)

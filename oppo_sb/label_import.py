"""Import preference labels from Preference Transformer and Uni-RLHF into ``oppo-prefs``.

Both projects store, per query, the global start index of two segments in the dataset's
concatenated transitions and a label: 0 (first better), 1 (second better) or -1 (equal).
Labels map to y = 0, 1 and 0.5; global indices map to (episode, start) through cumulative
episode lengths, in the dataset's episode order.

Accepted inputs:
- a Preference Transformer folder: ``indices_num<N>``, ``indices_2_num<N>`` and
  ``label_human`` (pickles of lists or numpy arrays);
- one ``.npz`` / ``.pkl`` file holding a mapping with the start indices under
  ``indices_1`` / ``indices`` / ``start_indices`` and ``indices_2`` / ``start_indices_2``, and the
  labels under ``human_label`` / ``label_human`` / ``labels`` / ``label`` (Uni-RLHF's keys),
  one per query or as one-hot rows of two;
- imitation's ``PreferenceDataset`` (``.save`` pickles it): each fragment is located in the
  dataset by its observations and actions; imitation's ``preferences`` (P(fragment 1
  preferred)) become y = 1 - preference.
Pickles are read with an unpickler that builds only lists, dicts, numbers, numpy arrays and
inert stand-ins for imitation's two data classes; nothing else can be loaded.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from oppo_sb.data import TrajectoryDataset
from oppo_sb.errors import OPPOError
from oppo_sb.preferences import PreferenceSet

_FIRST_KEYS = ("indices_1", "indices", "start_indices", "start_indices_1")
_SECOND_KEYS = ("indices_2", "start_indices_2")
_LABEL_KEYS = ("human_label", "label_human", "labels", "label")
_ALLOWED = {
    ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"), ("builtins", "list"), ("builtins", "dict"),
    ("collections", "OrderedDict"),
}


class _Record:
    """Inert stand-in for a pickled imitation object: it only receives its attributes."""


_STAND_INS = {
    ("imitation.algorithms.preference_comparisons", "PreferenceDataset"),
    ("imitation.data.types", "TrajectoryWithRew"),
    ("imitation.data.types", "Trajectory"),
}


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _STAND_INS:
            return type(name, (_Record,), {})
        if (module, name) not in _ALLOWED:
            raise OPPOError(f"refusing to unpickle {module}.{name}: label files may hold only "
                            "lists, numbers and numpy arrays")
        return super().find_class(module, name)


READABLE = ("a Preference Transformer label folder, a Uni-RLHF-style .pkl / .npz label file "
            "or an imitation PreferenceDataset pickle")


def safe_unpickle(data: bytes, source: str | Path = "the pickle") -> Any:
    try:
        return _RestrictedUnpickler(io.BytesIO(data)).load()
    except OPPOError:
        raise
    except Exception as exc:
        detail = str(exc).splitlines()[0][:80] if str(exc) else ""
        raise OPPOError(f"{source} is not a label file oppo-sb reads (unpickling failed: "
                        f"{type(exc).__name__}{': ' + detail if detail else ''}); pass "
                        f"{READABLE}") from None


def _read_mapping(path: Path) -> dict[str, Any]:
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as npz:
                return {k: npz[k] for k in npz.files}
        except ValueError as exc:
            raise OPPOError(f"{path} needs pickle to load ({exc}); store plain arrays") from None
    content = safe_unpickle(path.read_bytes(), path)
    if not isinstance(content, dict):
        raise OPPOError(f"{path} holds a {type(content).__name__}, expected a mapping of arrays")
    return content


def _pick(mapping: dict[str, Any], keys: tuple[str, ...], what: str, source: Path) -> np.ndarray:
    for key in keys:
        if key in mapping:
            return np.asarray(mapping[key])
    raise OPPOError(f"{source} has no {what} (looked for {', '.join(keys)})")


def read_label_file(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first start indices, second start indices, labels) from a PT folder or one file."""
    source = Path(path)
    if not source.exists():
        raise OPPOError(f"label source {source} does not exist")
    if source.is_dir():
        first = sorted(source.glob("indices_num*"))
        second = sorted(source.glob("indices_2_num*"))
        labels = source / "label_human"
        if not (first and second and labels.exists()):
            raise OPPOError(f"{source} is not a Preference Transformer label folder (needs "
                            "indices_num<N>, indices_2_num<N> and label_human)")
        arrays = [np.asarray(safe_unpickle(p.read_bytes(), p)) for p in (first[0], second[0])]
        return (arrays[0].reshape(-1), arrays[1].reshape(-1),
                _label_column(np.asarray(safe_unpickle(labels.read_bytes(), labels)), labels))
    mapping = _read_mapping(source)
    return (_pick(mapping, _FIRST_KEYS, "first-segment indices", source).reshape(-1),
            _pick(mapping, _SECOND_KEYS, "second-segment indices", source).reshape(-1),
            _label_column(_pick(mapping, _LABEL_KEYS, "labels", source), source))


def _label_column(labels: np.ndarray, source: str | Path) -> np.ndarray:
    """One label per query: 0, 1 or -1 as given, or one-hot rows (N, 2) ([1, 0] first
    better, [0, 1] second, [0.5, 0.5] equal), read as their second column: P(second)."""
    if labels.ndim == 2 and labels.shape[1] == 2:
        rows = labels.astype(np.float64)
        if not (np.isclose(rows.sum(1), 1.0) & (rows >= 0).all(1)).all():
            row = int(np.argmax(~(np.isclose(rows.sum(1), 1.0) & (rows >= 0).all(1))))
            raise OPPOError(f"{source}: label row {row} ({rows[row].tolist()}) is not one-hot "
                            "([1, 0], [0, 1] or [0.5, 0.5])")
        return rows[:, 1]
    if labels.ndim > 1 and labels.size != labels.shape[0]:
        raise OPPOError(f"{source}: labels of shape {labels.shape}; expected one per query "
                        "(0, 1 or -1) or one-hot rows of two")
    return labels.reshape(-1)


def from_global_indices(dataset: TrajectoryDataset, first: np.ndarray, second: np.ndarray,
                        labels: np.ndarray, length: int,
                        origin: str = "converted") -> PreferenceSet:
    """Pairs whose segments start at global transition indices of ``dataset``."""
    count = min(len(first), len(second), len(labels))
    if len({len(first), len(second), len(labels)}) != 1:
        raise OPPOError(f"index and label arrays differ in length ({len(first)}, {len(second)}, "
                        f"{len(labels)}); they must describe the same queries")
    labels = np.asarray(labels, dtype=np.float64)
    bad = ~np.isin(labels, (0.0, 1.0, -1.0, 0.5))
    if bad.any():
        row = int(np.argmax(bad))
        raise OPPOError(f"query {row}: label {labels[row]} is not 0, 1 or -1")
    y = np.where(labels == -1, 0.5, labels)
    columns = {}
    for side, starts in (("i", first), ("j", second)):
        g = np.asarray(starts, dtype=np.int64)[:count]
        if (g < 0).any() or (g >= dataset.num_steps).any():
            row = int(np.argmax((g < 0) | (g >= dataset.num_steps)))
            raise OPPOError(f"query {row}: global index {g[row]} is outside the dataset's "
                            f"{dataset.num_steps} steps; was it labelled on another dataset?")
        pos = np.searchsorted(dataset.offsets, g, side="right") - 1
        columns[f"episode_id_{side}"] = dataset.episode_ids[pos]
        columns[f"start_{side}"] = g - dataset.offsets[pos]
    prefs = PreferenceSet.create(columns["episode_id_i"], columns["start_i"],
                                 columns["episode_id_j"], columns["start_j"], length, y[:count],
                                 dataset, source="human", teacher={"converted_from": origin},
                                 query_id=np.arange(count))
    prefs.validate(dataset)
    return prefs


def is_imitation_file(path: str | Path) -> bool:
    """Whether ``path`` is a pickle of imitation's ``PreferenceDataset``."""
    source = Path(path)
    if not source.is_file() or source.suffix == ".npz":
        return False
    try:
        content = safe_unpickle(source.read_bytes(), source)
    except OPPOError:
        return False
    return hasattr(content, "fragments1")


def from_imitation(dataset: TrajectoryDataset, path: str | Path) -> PreferenceSet:
    """Pairs from an imitation ``PreferenceDataset`` pickle whose fragments come from
    ``dataset`` (each fragment must match a segment's observations and actions)."""
    source = Path(path)
    if not source.is_file():
        raise OPPOError(f"imitation preference file {source} does not exist")
    content = safe_unpickle(source.read_bytes(), source)
    if not all(hasattr(content, k) for k in ("fragments1", "fragments2", "preferences")):
        raise OPPOError(f"{source} is not an imitation PreferenceDataset")
    index: dict[bytes, list[int]] = {}
    for g, row in enumerate(np.round(dataset.observations, 4)):
        index.setdefault(row.tobytes(), []).append(g)
    columns: dict[str, list[int]] = {"episode_id_i": [], "start_i": [], "episode_id_j": [],
                                     "start_j": [], "length": []}
    for k, pair in enumerate(zip(content.fragments1, content.fragments2, strict=True)):
        lengths = {len(f.acts) for f in pair}
        if len(lengths) != 1:
            raise OPPOError(f"pair {k}: fragments differ in length {sorted(lengths)}; oppo-prefs "
                            "pairs compare segments of one length")
        for side, fragment in zip(("i", "j"), pair, strict=True):
            found = _locate(dataset, index, np.asarray(fragment.obs), np.asarray(fragment.acts))
            if found is None:
                raise OPPOError(f"pair {k}: fragment {side} matches no segment of the dataset; "
                                "were the labels made on another dataset?")
            pos = int(np.searchsorted(dataset.offsets, found, side="right") - 1)
            columns[f"episode_id_{side}"].append(int(dataset.episode_ids[pos]))
            columns[f"start_{side}"].append(int(found - dataset.offsets[pos]))
        columns["length"].append(lengths.pop())
    y = 1.0 - np.asarray(content.preferences, dtype=np.float64)
    prefs = PreferenceSet.create(columns["episode_id_i"], columns["start_i"],
                                 columns["episode_id_j"], columns["start_j"],
                                 np.asarray(columns["length"]), y, dataset, source="human",
                                 teacher={"converted_from": f"imitation:{source}"})
    prefs.validate(dataset)
    return prefs


def _locate(dataset: TrajectoryDataset, index: dict[bytes, list[int]], obs: np.ndarray,
            acts: np.ndarray) -> int | None:
    """Global index where the dataset holds these observations (T+1 or T rows) and actions."""
    steps = len(acts)
    key = np.round(obs[0].astype(np.float32), 4).tobytes()
    for g in index.get(key, []):
        pos = int(np.searchsorted(dataset.offsets, g, side="right") - 1)
        if g + steps > dataset.offsets[pos + 1]:
            continue
        if np.allclose(dataset.observations[g:g + steps], obs[:steps], atol=1e-5) and \
                np.allclose(dataset.actions[g:g + steps], acts, atol=1e-5):
            return g
    return None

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
  labels under ``human_label`` / ``label_human`` / ``labels`` / ``label`` (Uni-RLHF's keys).
Pickles are read with an unpickler that builds only lists, numbers and numpy arrays.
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


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _ALLOWED:
            raise OPPOError(f"refusing to unpickle {module}.{name}: label files may hold only "
                            "lists, numbers and numpy arrays")
        return super().find_class(module, name)


def safe_unpickle(data: bytes) -> Any:
    try:
        return _RestrictedUnpickler(io.BytesIO(data)).load()
    except OPPOError:
        raise
    except Exception as exc:
        raise OPPOError(f"cannot read the pickle ({type(exc).__name__}: {exc})") from None


def _read_mapping(path: Path) -> dict[str, Any]:
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as npz:
                return {k: npz[k] for k in npz.files}
        except ValueError as exc:
            raise OPPOError(f"{path} needs pickle to load ({exc}); store plain arrays") from None
    content = safe_unpickle(path.read_bytes())
    if not isinstance(content, dict):
        raise OPPOError(f"{path} holds a {type(content).__name__}, expected a mapping of arrays")
    return content


def _pick(mapping: dict[str, Any], keys: tuple[str, ...], what: str, source: Path) -> np.ndarray:
    for key in keys:
        if key in mapping:
            return np.asarray(mapping[key]).reshape(-1)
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
        arrays = [np.asarray(safe_unpickle(p.read_bytes())).reshape(-1)
                  for p in (first[0], second[0], labels)]
        return arrays[0], arrays[1], arrays[2]
    mapping = _read_mapping(source)
    return (_pick(mapping, _FIRST_KEYS, "first-segment indices", source),
            _pick(mapping, _SECOND_KEYS, "second-segment indices", source),
            _pick(mapping, _LABEL_KEYS, "labels", source))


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

"""Preference labels in the ``oppo-prefs`` format and a scripted teacher.

A set is a folder with ``metadata.json`` and ``pairs.csv`` (or ``pairs.npz`` /
``pairs.parquet``), or a ``.zip`` holding the same two files. Each row compares segment i
``[start_i, start_i + length)`` of episode ``episode_id_i`` with segment j; ``y`` is
P(segment j preferred): 1 means j is better, 0 means i is better, 0.5 is a tie.
"""

from __future__ import annotations

import csv
import io
import json
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from oppo_sb.config import OPPOConfig
from oppo_sb.data import Batch, TrajectoryDataset
from oppo_sb.errors import OPPOError
from oppo_sb.minari_io import as_trajectory_dataset
from oppo_sb.save_util import atomic_folder, atomic_zip, check_output, read_json

FORMAT_NAME = "oppo-prefs"
FORMAT_VERSION = 1
INT_COLUMNS = ("episode_id_i", "start_i", "episode_id_j", "start_j", "length")
COLUMNS = (*INT_COLUMNS, "y")
OPTIONAL_COLUMNS = ("annotator_id", "query_id", "split")
HELD_OUT_SPLITS = ("val", "valid", "validation", "test")
TRAIN_SPLITS = ("train", "training", "", "none", "nan")
"""``split`` values of rows trained on: the names, and an empty cell (a null comes out of a
Parquet or pandas column as "None" or "nan")."""
MAX_QUERIES = 10_000_000
"""The scripted teacher's largest budget (its pairs then take about 0.5 GB)."""


@dataclass
class PreferenceSet:
    """Labelled segment pairs pointing into one dataset (see the module docstring).

    :param pairs: column name -> 1-D array; the six required columns and any optional ones
    :param metadata: the ``metadata.json`` mapping
    """

    pairs: dict[str, np.ndarray]
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        missing = [c for c in COLUMNS if c not in self.pairs]
        if missing:
            raise OPPOError(f"preference pairs lack column(s) {', '.join(missing)}; required "
                            f"columns are {', '.join(COLUMNS)}")
        extra = sorted(set(self.pairs) - set(COLUMNS) - set(OPTIONAL_COLUMNS))
        if extra:
            raise OPPOError(f"unknown preference column(s) {', '.join(extra)}; optional columns "
                            f"are {', '.join(OPTIONAL_COLUMNS)}")
        n = len(self.pairs["y"])
        for name in COLUMNS:
            values = np.asarray(self.pairs[name])
            if values.ndim != 1 or len(values) != n:
                raise OPPOError(f"preference column {name} must be 1-D with {n} rows")
            if name in INT_COLUMNS:
                if not np.issubdtype(values.dtype, np.integer):
                    raise OPPOError(f"preference column {name} must hold integers")
                values = values.astype(np.int64)
            else:
                try:
                    values = values.astype(np.float64)
                except (TypeError, ValueError):
                    raise OPPOError("preference column y must hold numbers in [0, 1], "
                                    "P(segment j preferred)") from None
            self.pairs[name] = values
        for name in OPTIONAL_COLUMNS:
            if name in self.pairs:
                self.pairs[name] = np.asarray(self.pairs[name]).astype(str)
        self._check_rows()

    def __len__(self) -> int:
        return len(self.pairs["y"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.pairs[name]

    @classmethod
    def create(cls, episode_id_i: Any, start_i: Any, episode_id_j: Any, start_j: Any,
               length: Any, y: Any, dataset: Any, source: str = "human",
               teacher: dict[str, Any] | None = None, **optional: Any) -> PreferenceSet:
        """Build a set for ``dataset`` (MinariDataset, Minari id or TrajectoryDataset) from
        columns, filling in the metadata."""
        pairs = {"episode_id_i": np.asarray(episode_id_i), "start_i": np.asarray(start_i),
                 "episode_id_j": np.asarray(episode_id_j), "start_j": np.asarray(start_j),
                 "length": np.broadcast_to(np.asarray(length), np.shape(y)).copy(),
                 "y": np.asarray(y)}
        pairs.update({k: np.asarray(v) for k, v in optional.items()})
        return cls(pairs, dataset_metadata(as_trajectory_dataset(dataset), source,
                                           teacher or {}))

    # ----------------------------------------------------------------------------- checks
    def _check_rows(self) -> None:
        p = self.pairs
        checks = [
            (~np.isfinite(p["y"]) | (p["y"] < 0) | (p["y"] > 1), "y must be in [0, 1]"),
            (p["length"] < 1, "length must be >= 1"),
            ((p["start_i"] < 0) | (p["start_j"] < 0), "start must be >= 0"),
        ]
        if "split" in p:
            known = np.isin(_split_names(p["split"]), TRAIN_SPLITS + HELD_OUT_SPLITS)
            checks.append((~known, "split must be train (or empty) or held out "
                                   f"({', '.join(HELD_OUT_SPLITS)}), not {{split!r}}"))
        for bad, message in checks:
            if bad.any():
                row = int(np.argmax(bad))
                split = str(p["split"][row]) if "split" in p else None
                raise self._row_error(row, message.format(split=split))
        if self.metadata:
            _check_metadata(self.metadata)

    def _row_error(self, row: int, message: str) -> OPPOError:
        """The error for the first bad pair: its 0-based row (pairs.csv's first row after
        the header is row 0) and its values."""
        values = ", ".join(f"{c}={self.pairs[c][row]}" for c in COLUMNS)
        return OPPOError(f"preference row {row} (0-based): {message} ({values})")

    def validate(self, dataset: Any) -> None:
        """Check that every row points inside ``dataset`` (MinariDataset, Minari id or
        TrajectoryDataset) and that the set was made for it."""
        dataset = as_trajectory_dataset(dataset)
        if len(self) == 0:
            raise OPPOError("the preference set is empty; label at least one pair "
                            "(e.g. with 'oppo-sb label')")
        meta = self.metadata
        expected = meta.get("dataset_id")
        if expected and dataset.dataset_id and expected != dataset.dataset_id:
            raise OPPOError(f"the preference set was made for dataset {expected!r}, not "
                            f"{dataset.dataset_id!r}; pass the matching dataset or relabel")
        for key, actual in zip(("dataset_total_episodes", "dataset_total_steps"),
                               dataset.whole, strict=True):
            if key in meta and int(meta[key]) != actual:
                raise OPPOError(f"the preference set expects {key.removeprefix('dataset_')} = "
                                f"{meta[key]} but the dataset has {actual}; it was made for "
                                "another version of the dataset")
        for side in ("i", "j"):
            ids = self.pairs[f"episode_id_{side}"]
            positions, found = dataset.lookup(ids)
            if not found.all():
                row = int(np.argmax(~found))
                part = (f"; the dataset is part of one ({dataset.num_episodes} of "
                        f"{dataset.whole[0]} episodes): keep the pairs inside it with "
                        "prefs.within(dataset)") if dataset.is_part else ""
                raise self._row_error(row, f"episode_id_{side}={ids[row]} is not in the "
                                           f"dataset{part}")
            ep_len = dataset.lengths[positions]
            over = self.pairs[f"start_{side}"] + self.pairs["length"] > ep_len
            if over.any():
                row = int(np.argmax(over))
                raise self._row_error(row, f"start_{side} + length exceeds the episode's "
                                           f"{ep_len[row]} steps")

    @property
    def decided(self) -> np.ndarray:
        """Rows that prefer one segment (y != 0.5); a tie orders nothing."""
        return self.pairs["y"] != 0.5

    @property
    def all_ties(self) -> bool:
        """Whether every pair is a tie (y = 0.5): nothing in the set prefers anything."""
        return not self.decided.any()

    def require_preferences(self) -> None:
        """Refuse a set of ties only (:attr:`all_ties`)."""
        if self.all_ties:
            raise OPPOError("every preference pair is a tie (y = 0.5), so there is no "
                            "preference to learn; label pairs whose segments differ (a "
                            "constant reward per step ties every scripted pair: score survival "
                            "with scripted_preferences(..., horizon=H) or 'oppo-sb label' / "
                            "'oppo-sb train' --horizon H, H above the segment length)")

    def split_mask(self) -> np.ndarray | None:
        """Rows marked held-out by the optional ``split`` column, or None without one."""
        if "split" not in self.pairs:
            return None
        return np.isin(_split_names(self.pairs["split"]), HELD_OUT_SPLITS)

    def train_val_split(self, val_fraction: float, seed: int
                        ) -> tuple[PreferenceSet, PreferenceSet | None]:
        """(train, held-out): the ``split`` column's rows if it exists, else a seeded random
        ``val_fraction`` of the rows (None when that is no row)."""
        held_out = self.split_mask()
        if held_out is None:
            n_val = int(len(self) * val_fraction)
            if n_val == 0:
                return self, None
            held_out = np.zeros(len(self), bool)
            # Seeded apart from any sampling stream, so a resumed run holds out the same rows.
            held_out[np.random.default_rng(seed).permutation(len(self))[:n_val]] = True
        if held_out.all():
            raise OPPOError("every preference row is marked held-out by its split column; "
                            "mark some rows as train")
        val = self.subset(held_out) if held_out.any() else None
        return self.subset(~held_out), val

    def segments(self, dataset: TrajectoryDataset, rows: np.ndarray) -> tuple[Batch, Batch]:
        """Both sides of pairs ``rows`` from ``dataset``, left-padded to the set's longest
        segment (so batches of any rows have one width)."""
        width = int(self.pairs["length"].max())
        lengths = self.pairs["length"][rows]
        side_i, side_j = (
            dataset.gather(dataset.lookup(self.pairs[f"episode_id_{side}"][rows])[0],
                           self.pairs[f"start_{side}"][rows], lengths, width)
            for side in ("i", "j"))
        return side_i, side_j

    def subset(self, rows: np.ndarray) -> PreferenceSet:
        return PreferenceSet({k: v[rows] for k, v in self.pairs.items()}, dict(self.metadata))

    def within(self, dataset: Any) -> PreferenceSet:
        """The pairs whose two episodes are both in ``dataset``: the labels of one part of a
        Minari dataset (``split_dataset``, ``filter_episodes``) made on the whole of it."""
        dataset = as_trajectory_dataset(dataset)
        inside = np.ones(len(self), bool)
        for side in ("i", "j"):
            inside &= dataset.lookup(self.pairs[f"episode_id_{side}"])[1]
        return self.subset(inside)

    # ------------------------------------------------------------------------------- I/O
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write a folder (``pairs.csv`` + ``metadata.json``), or one ``.zip`` if the path ends
        in .zip. The target appears whole or not at all."""
        if not self.metadata:
            raise OPPOError("the preference set has no metadata; build it with "
                            "PreferenceSet.create(..., dataset=...) or scripted_preferences")
        target = Path(path)
        files = {"metadata.json": json.dumps(self.metadata, indent=2).encode(),
                 "pairs.csv": self._csv_bytes()}
        check_set_output(target)
        if target.suffix == ".zip":
            return atomic_zip(target, files)
        return atomic_folder(target, files)

    def _csv_bytes(self) -> bytes:
        columns = [*COLUMNS, *(c for c in OPTIONAL_COLUMNS if c in self.pairs)]
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(columns)
        values = [self.pairs[c].tolist() for c in columns]
        writer.writerows(zip(*values, strict=True))
        return buffer.getvalue().encode()

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> PreferenceSet:
        """Read a folder or ``.zip`` written by :meth:`save` (CSV, NPZ or Parquet pairs)."""
        source = Path(path)
        if not source.exists():
            raise OPPOError(f"preference set {source} does not exist; create one with "
                            "'oppo-sb label' or PreferenceSet.save")
        files = _read_set_files(source)
        if "metadata.json" not in files:
            raise OPPOError(f"{source} has no metadata.json; it is not an oppo-prefs set")
        metadata = read_json(files["metadata.json"], f"{source}/metadata.json")
        if not isinstance(metadata, dict):
            raise OPPOError(f"{source}/metadata.json must hold a JSON object")
        _check_metadata(metadata)
        if "pairs.csv" in files:
            pairs = _read_csv(files["pairs.csv"])
        elif "pairs.npz" in files:
            pairs = _read_npz(files["pairs.npz"])
        elif "pairs.parquet" in files:
            pairs = _read_parquet(files["pairs.parquet"])
        else:
            raise OPPOError(f"{source} has no pairs.csv, pairs.npz or pairs.parquet")
        return cls(pairs, metadata)


def check_set_output(path: str | os.PathLike[str], option: str = "output") -> None:
    """Refuse a place a preference set cannot go (a ``.zip`` file or a folder), before any
    work: an existing folder must be a set already, and its parent must be writable."""
    target = Path(path)
    zipped = target.suffix == ".zip"
    if not zipped and target.exists() and not (target / "metadata.json").exists():
        raise OPPOError(f"{option} {target} exists and is not a preference set; choose another "
                        "path")
    check_output(target, option, folder=not zipped)


SET_FILES = ("metadata.json", "pairs.csv", "pairs.npz", "pairs.parquet")


def _read_set_files(source: Path) -> dict[str, bytes]:
    """The set's own files, each taken by its exact path inside the set's root: the folder,
    or a zip's top level (or its one top-level folder, as zipping a folder makes). Nothing
    else in the folder or archive is read."""
    if source.is_dir():
        return {name: (source / name).read_bytes() for name in SET_FILES
                if (source / name).is_file()}
    try:
        with zipfile.ZipFile(source) as zf:
            names = set(zf.namelist())
            roots = sorted({n.removesuffix("metadata.json") for n in names
                            if n == "metadata.json"
                            or (n.count("/") == 1 and n.endswith("/metadata.json"))})
            if not roots:
                raise OPPOError(f"{source} has no metadata.json at its top level; it is not "
                                "an oppo-prefs set")
            if len(roots) > 1:
                raise OPPOError(f"{source} holds {len(roots)} preference sets "
                                f"({', '.join(r or '/' for r in sorted(roots))}); zip one")
            return {name: zf.read(roots[0] + name) for name in SET_FILES
                    if roots[0] + name in names}
    except zipfile.BadZipFile:
        raise OPPOError(f"{source} is neither a preference folder nor a .zip of one") from None
    except (zlib.error, EOFError, OSError) as exc:
        raise OPPOError(f"{source} is corrupt or truncated ({type(exc).__name__}); re-create "
                        "or re-download it") from None


def _split_names(split: np.ndarray) -> np.ndarray:
    return np.char.strip(np.char.lower(split))


def dataset_metadata(dataset: TrajectoryDataset, source: str,
                     teacher: dict[str, Any]) -> dict[str, Any]:
    return {"format": FORMAT_NAME, "version": FORMAT_VERSION,
            "dataset_id": dataset.dataset_id, "dataset_total_episodes": dataset.whole[0],
            "dataset_total_steps": dataset.whole[1], "source": source, "teacher": teacher}


def _check_metadata(meta: dict[str, Any]) -> None:
    if meta.get("format") != FORMAT_NAME:
        raise OPPOError(f"metadata format is {meta.get('format')!r}, expected {FORMAT_NAME!r}")
    if meta.get("version") != FORMAT_VERSION:
        raise OPPOError(f"oppo-prefs version {meta.get('version')!r} is not supported (this "
                        f"oppo-sb reads version {FORMAT_VERSION}); upgrade oppo-sb")
    if "source" not in meta:
        raise OPPOError('metadata.json lacks "source": add "source": "human" (or "scripted" '
                        "for labels computed from rewards)")
    if meta["source"] not in ("scripted", "human"):
        raise OPPOError(f"metadata source must be 'scripted' or 'human', not {meta['source']!r}")
    if not isinstance(meta.get("dataset_id"), str | None):
        raise OPPOError(f"metadata dataset_id must be a Minari id string, not "
                        f"{meta['dataset_id']!r}")
    for key in ("dataset_total_episodes", "dataset_total_steps"):
        value = meta.get(key)
        if key in meta and (isinstance(value, bool) or not isinstance(value, int)
                            or not 0 <= value < 2**63):
            raise OPPOError(f"metadata {key} must be a whole number >= 0, not {value!r}; fix "
                            "metadata.json or drop the field")
    if not isinstance(meta.get("teacher", {}), dict):
        raise OPPOError("metadata teacher must be a JSON object")


def _read_csv(data: bytes) -> dict[str, np.ndarray]:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise OPPOError(f"pairs.csv is not UTF-8 text (byte {exc.start}); save it as UTF-8 "
                        "CSV") from None
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise OPPOError("pairs.csv is empty; it needs a header row") from None
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        seen = ",".join(header)
        raise OPPOError(f"pairs.csv lacks column(s) {', '.join(missing)}; its header reads "
                        f"{seen[:80]!r} (the names are lower case, the separator a comma)")
    columns: dict[str, list[Any]] = {h: [] for h in header}
    for row in reader:
        if not row:
            continue
        if len(row) != len(header):
            raise OPPOError(f"pairs.csv line {reader.line_num} has {len(row)} fields, the header "
                            f"has {len(header)}")
        for name, value in zip(header, row, strict=True):
            try:
                if name in INT_COLUMNS:
                    number = int(value)
                    if not -2**63 <= number < 2**63:
                        raise ValueError
                    columns[name].append(number)
                elif name == "y":
                    columns[name].append(float(value))
                else:
                    columns[name].append(value)
            except ValueError:
                kind = "an integer" if name in INT_COLUMNS else "a number"
                raise OPPOError(f"pairs.csv line {reader.line_num}: {name}={value!r} is not "
                                f"{kind}") from None
    return {k: np.asarray(v, dtype=np.int64 if k in INT_COLUMNS else None)
            for k, v in columns.items()}


def _read_npz(data: bytes) -> dict[str, np.ndarray]:
    if not data.startswith(b"PK"):
        raise OPPOError("pairs.npz is not a readable .npz archive; write it with numpy.savez")
    name = ""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            columns = {}
            for name in npz.files:
                columns[name] = npz[name]
            return columns
    except ValueError as exc:
        if "allow_pickle" not in str(exc):  # a damaged array header, not an object array
            raise OPPOError(f"pairs.npz column {name!r} is damaged; write it again with "
                            "numpy.savez") from None
        raise OPPOError(f"pairs.npz column {name!r} holds Python objects, which are not read "
                        "without pickle; save it as numbers or fixed-width strings "
                        "(numpy.asarray(column, dtype=str))") from None
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
        raise OPPOError(f"pairs.npz is not a readable .npz archive ({type(exc).__name__}); "
                        "write it with numpy.savez") from None


def _read_parquet(data: bytes) -> dict[str, np.ndarray]:
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise OPPOError("pairs.parquet needs pyarrow: pip install pyarrow") from None
    try:
        table = pq.read_table(io.BytesIO(data))
    except Exception as exc:  # pyarrow's own error types for a damaged file
        raise OPPOError(f"pairs.parquet is not a readable Parquet file ({type(exc).__name__})"
                        ) from None
    return {name: table.column(name).to_numpy() for name in table.column_names}


def scripted_preferences(dataset: Any, num_queries: int = 500,
                         segment_len: int | None = None, tie_threshold: float = 0.0,
                         mistake_rate: float = 0.0, gamma: float = 1.0,
                         seed: int = 0, horizon: int | None = None) -> PreferenceSet:
    """Label ``num_queries`` random segment pairs of ``dataset`` (MinariDataset, Minari id
    or TrajectoryDataset) by their true (discounted) return.

    :param segment_len: steps per segment (default: OPPOConfig's context_len K, as ``train``
        uses); episodes shorter than this are never sampled
    :param tie_threshold: returns closer than this (absolute) are a tie, y = 0.5
    :param mistake_rate: probability of flipping a non-tie label (BPref's mistake teacher)
    :param gamma: discount of rewards within a segment (1 = plain sum)
    :param horizon: score a segment by the return of this many steps from its start,
        truncated at the episode's end (the public OPPO code's teacher uses 200 for 20-step
        windows, which rewards staying alive); default ``segment_len``, the segment's own
        return
    """
    if segment_len is None:
        segment_len = OPPOConfig().context_len
    for name, count in (("num_queries", num_queries), ("segment_len", segment_len),
                        ("seed", seed)):
        if isinstance(count, bool) or not isinstance(count, int | np.integer):
            raise OPPOError(f"{name} must be an integer, got {count!r}")
    for name, number in (("tie_threshold", tie_threshold), ("mistake_rate", mistake_rate),
                         ("gamma", gamma)):
        if isinstance(number, bool) or not isinstance(number, int | float) \
                or not np.isfinite(number):
            raise OPPOError(f"{name} must be a finite number, got {number!r}")
    if segment_len < 1:
        raise OPPOError(f"segment_len must be >= 1, got {segment_len}")
    horizon = segment_len if horizon is None else horizon
    if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1:
        raise OPPOError(f"horizon must be a positive number of steps, got {horizon!r}")
    dataset = as_trajectory_dataset(dataset)
    if dataset.rewards is None:
        raise OPPOError("the scripted teacher needs a dataset with rewards")
    if not 1 <= num_queries <= MAX_QUERIES:
        raise OPPOError(f"num_queries must be in [1, {MAX_QUERIES:,}], got {num_queries}")
    if not 0 <= mistake_rate <= 1 or tie_threshold < 0 or not 0 < gamma <= 1:
        raise OPPOError("need 0 <= mistake_rate <= 1, tie_threshold >= 0, 0 < gamma <= 1")
    rng = np.random.default_rng(seed)
    pos, starts = sample_segment_pairs(dataset, num_queries, segment_len, rng)
    returns = _horizon_returns(dataset, pos, starts, int(horizon), gamma)
    y = (returns[1] > returns[0]).astype(np.float64)
    flip = rng.random(num_queries) < mistake_rate
    y[flip] = 1.0 - y[flip]
    y[np.abs(returns[1] - returns[0]) <= tie_threshold] = 0.5
    teacher = {"kind": "return", "num_queries": num_queries, "segment_len": segment_len,
               "tie_threshold": tie_threshold, "mistake_rate": mistake_rate, "gamma": gamma,
               "seed": seed, "horizon": int(horizon)}
    return PreferenceSet.create(dataset.episode_ids[pos[0]], starts[0],
                                dataset.episode_ids[pos[1]], starts[1], segment_len, y,
                                dataset, source="scripted", teacher=teacher,
                                query_id=np.arange(num_queries))


def sample_segment_pairs(dataset: TrajectoryDataset, num_queries: int, segment_len: int,
                         rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random segment pairs: episode positions and starts, each (2, num_queries), row 0 the
    i segments and row 1 the j segments. An episode is drawn in proportion to its number of
    full segments, then a start uniformly. The scripted teacher and ``oppo-sb annotate``
    both sample here."""
    starts_per_episode = dataset.lengths - segment_len + 1
    eligible = np.nonzero(starts_per_episode > 0)[0]
    if len(eligible) == 0:
        raise OPPOError(f"no episode has {segment_len} steps (the longest has "
                        f"{dataset.lengths.max()}); choose a smaller segment length")
    weights = starts_per_episode[eligible] / starts_per_episode[eligible].sum()
    pos = rng.choice(eligible, size=(2, num_queries), p=weights)
    starts = (rng.random((2, num_queries)) * starts_per_episode[pos]).astype(np.int64)
    return pos, starts


def _horizon_returns(dataset: TrajectoryDataset, positions: np.ndarray, starts: np.ndarray,
                     horizon: int, gamma: float, chunk: int = 2048) -> np.ndarray:
    """Discounted return of the ``horizon`` steps from each start, cut at its episode's end.
    positions, starts (..., Q) -> (..., Q); computed in chunks of queries to bound memory."""
    assert dataset.rewards is not None
    discount = gamma ** np.arange(horizon)
    steps = np.arange(horizon)
    flat_pos, flat_start = positions.reshape(-1), starts.reshape(-1)
    out = np.empty(flat_pos.shape, dtype=np.float64)
    for k in range(0, len(flat_pos), chunk):
        pos, start = flat_pos[k:k + chunk, None], flat_start[k:k + chunk, None]
        inside = start + steps < dataset.lengths[pos]
        index = dataset.offsets[pos] + np.where(inside, start + steps, 0)
        out[k:k + chunk] = (np.where(inside, dataset.rewards[index], 0.0) * discount).sum(-1)
    return out.reshape(positions.shape)


def as_preference_set(preferences: Any) -> PreferenceSet:
    if isinstance(preferences, PreferenceSet):
        return preferences
    if isinstance(preferences, (str, os.PathLike)):
        return PreferenceSet.load(preferences)
    raise OPPOError(f"cannot read preferences from {type(preferences).__name__}; pass a path "
                    "to an oppo-prefs set or a PreferenceSet")

"""Human answers kept in an ``oppo-prefs`` set folder as they are given.

The queries are the scripted teacher's segment pairs (:func:`sample_segment_pairs`) for a
fixed (count, segment length, seed), recorded in ``metadata.json`` under ``teacher``, so a
restart and a second annotator see the same pairs under the same ``query_id``. Each answer
rewrites ``pairs.csv`` atomically (temporary file, then rename) under a file lock, so two
servers on one folder never lose each other's rows and a kill loses at most the answer in
flight. Skips are not preference rows; they go to ``skipped.csv`` beside the set's files,
which readers of the set ignore.
"""

from __future__ import annotations

import csv
import fcntl
import io
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from oppo_sb.data import TrajectoryDataset
from oppo_sb.errors import OPPOError
from oppo_sb.preferences import (
    COLUMNS,
    PreferenceSet,
    dataset_metadata,
    sample_segment_pairs,
)
from oppo_sb.save_util import atomic_bytes, atomic_folder, check_output

CHOICES = {"left": 0.0, "right": 1.0, "equal": 0.5}
"""Answer -> y, P(the right segment j is preferred)."""
PAIR_COLUMNS = (*COLUMNS, "annotator_id", "query_id")
SKIPS = "skipped.csv"
SKIP_COLUMNS = ("annotator_id", "query_id")
LOCK = ".annotate.lock"


@dataclass(frozen=True)
class Query:
    """One segment pair to show: the left segment is i, the right one j."""

    query_id: int
    position_i: int
    start_i: int
    position_j: int
    start_j: int
    length: int


class AnswerStore:
    """The queries of one human set and one annotator's answers to them.

    :param dataset: the dataset the set points into
    :param folder: the set's folder (created with its metadata when new)
    :param num_queries, segment_len, seed: the sampler's arguments (a new set records them;
        an existing one must have been made with the same ones)
    :param annotator: this annotator's id, written on each of their rows
    """

    def __init__(self, dataset: TrajectoryDataset, folder: str | os.PathLike[str],
                 num_queries: int, segment_len: int, seed: int, annotator: str) -> None:
        self.dataset, self.folder, self.annotator = dataset, Path(folder), annotator
        sampler = {"num_queries": num_queries, "segment_len": segment_len, "seed": seed}
        check_sampler_args(dataset, sampler, annotator)
        self._open_folder(sampler)
        pos, starts = sample_segment_pairs(dataset, num_queries, segment_len,
                                           np.random.default_rng(seed))
        self.queries = [Query(q, int(pos[0, q]), int(starts[0, q]), int(pos[1, q]),
                              int(starts[1, q]), segment_len) for q in range(num_queries)]
        self._undo: list[tuple[str, int]] = []  # this session's ("answer" | "skip", query)

    def _open_folder(self, sampler: dict[str, int]) -> None:
        folder = self.folder
        if folder.suffix == ".zip":
            raise OPPOError(f"-o {folder}: annotate writes a folder, answer by answer; give a "
                            "folder name (zip it afterwards if you like)")
        check_output(folder, "-o", folder=True)
        meta_file = folder / "metadata.json"
        if folder.exists() and not meta_file.is_file():
            raise OPPOError(f"-o {folder} exists and is not a preference set; choose another "
                            "path")
        if not folder.exists():
            meta = dataset_metadata(self.dataset, "human", {"kind": "human",
                                                            "sampler": sampler})
            atomic_folder(folder, {"metadata.json": json.dumps(meta, indent=2).encode(),
                                   "pairs.csv": _csv(PAIR_COLUMNS, [])})
            return
        existing = PreferenceSet.load(folder)
        meta = existing.metadata
        mine = (self.dataset.dataset_id, *self.dataset.whole)
        theirs = (meta.get("dataset_id"), meta.get("dataset_total_episodes"),
                  meta.get("dataset_total_steps"))
        if theirs != mine:
            raise OPPOError(f"-o {folder} holds labels for dataset {theirs[0]} ({theirs[1]} "
                            f"episodes, {theirs[2]} steps), not {mine[0]} ({mine[1]} episodes,"
                            f" {mine[2]} steps); choose another -o")
        recorded = meta.get("teacher", {}).get("sampler")
        if meta.get("source") != "human" or recorded is None:
            raise OPPOError(f"-o {folder} is a {meta.get('source')} set, not one made by "
                            "'oppo-sb annotate'; choose another -o")
        if recorded != sampler:
            raise OPPOError(f"-o {folder} was sampled with --queries "
                            f"{recorded.get('num_queries')} --segment-len "
                            f"{recorded.get('segment_len')} --seed {recorded.get('seed')}; "
                            "pass the same to go on, or choose another -o")

    # ----------------------------------------------------------------------------- reading
    def answered(self) -> dict[int, float]:
        """This annotator's answers so far: query_id -> y."""
        rows = _read_rows(self.folder / "pairs.csv", PAIR_COLUMNS)
        return {int(r["query_id"]): float(r["y"]) for r in rows
                if r["annotator_id"] == self.annotator}

    def skipped(self) -> set[int]:
        rows = _read_rows(self.folder / SKIPS, SKIP_COLUMNS)
        return {int(r["query_id"]) for r in rows if r["annotator_id"] == self.annotator}

    def remaining(self) -> list[Query]:
        """The queries this annotator has neither answered nor skipped, in order."""
        done = self.answered().keys() | self.skipped()
        return [q for q in self.queries if q.query_id not in done]

    def next_query(self) -> Query | None:
        return next(iter(self.remaining()), None)

    # ----------------------------------------------------------------------------- writing
    def answer(self, query_id: int, choice: str) -> bool:
        """Record ``choice`` (left, right, equal or skip) for a query; False when this
        annotator had already answered or skipped it (the first answer stands)."""
        if choice not in (*CHOICES, "skip"):
            raise OPPOError(f"unknown answer {choice!r}; use left, right, equal or skip")
        query = self.queries[query_id]
        with self._locked():
            if query_id in self.answered() or query_id in self.skipped():
                return False
            if choice == "skip":
                self._rewrite(SKIPS, SKIP_COLUMNS,
                              lambda rows: [*rows, {"annotator_id": self.annotator,
                                                    "query_id": str(query_id)}])
            else:
                ids = self.dataset.episode_ids
                row = {"episode_id_i": ids[query.position_i], "start_i": query.start_i,
                       "episode_id_j": ids[query.position_j], "start_j": query.start_j,
                       "length": query.length, "y": CHOICES[choice],
                       "annotator_id": self.annotator, "query_id": query_id}
                self._rewrite("pairs.csv", PAIR_COLUMNS,
                              lambda rows: [*rows, {k: str(v) for k, v in row.items()}])
        self._undo.append(("skip" if choice == "skip" else "answer", query_id))
        return True

    def undo(self) -> int | None:
        """Take back this session's last answer or skip; returns its query id (None: none)."""
        if not self._undo:
            return None
        kind, query_id = self._undo.pop()
        name, columns = ("pairs.csv", PAIR_COLUMNS) if kind == "answer" else \
            (SKIPS, SKIP_COLUMNS)

        def drop(rows: list[dict[str, str]]) -> list[dict[str, str]]:
            return [r for r in rows if not (r["annotator_id"] == self.annotator
                                            and int(r["query_id"]) == query_id)]

        with self._locked():
            self._rewrite(name, columns, drop)
        return query_id

    @contextmanager
    def _locked(self) -> Iterator[None]:
        with open(self.folder / LOCK, "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def _rewrite(self, name: str, columns: tuple[str, ...], change: Any) -> None:
        rows = change(_read_rows(self.folder / name, columns))
        atomic_bytes(self.folder / name, _csv(columns, rows))


def check_sampler_args(dataset: TrajectoryDataset, sampler: dict[str, int],
                       annotator: str) -> None:
    if not annotator or any(c in annotator for c in ",\n\r\"") or annotator != annotator.strip():
        raise OPPOError(f"--annotator {annotator!r}: give a name without commas, quotes or "
                        "surrounding spaces")
    longest = int(dataset.lengths.max())
    if sampler["segment_len"] > longest:
        raise OPPOError(f"--segment-len {sampler['segment_len']}: the longest episode has "
                        f"{longest} steps; choose a smaller segment length")


def _csv(columns: tuple[str, ...], rows: list[dict[str, str]]) -> bytes:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue().encode()


def _read_rows(path: Path, columns: tuple[str, ...]) -> list[dict[str, str]]:
    if not path.exists():
        return []
    reader = csv.DictReader(io.StringIO(path.read_text(encoding="utf-8")))
    if reader.fieldnames is None:
        return []
    missing = [c for c in columns if c not in reader.fieldnames]
    if missing:
        raise OPPOError(f"{path} lacks column(s) {', '.join(missing)}; it was not written by "
                        "'oppo-sb annotate': choose another -o")
    return [{c: row[c] for c in columns} for row in reader]


# --------------------------------------------------------------------------------- report
def agreement_report(prefs: PreferenceSet, dataset: TrajectoryDataset | None) -> list[str]:
    """Lines: per annotator, answers, share of "equal", agreement with the scripted teacher
    (the true return of each segment, where the dataset has rewards) and with each other
    annotator on the queries both answered. Agreement counts equal answers too (three
    classes); "decided" counts only the pairs both sides called one way or the other."""
    if "annotator_id" not in prefs.pairs or len(prefs) == 0:
        return [f"no annotated pairs in this set (source: {prefs.metadata.get('source')})"]
    who = prefs["annotator_id"].astype(str)
    y = prefs["y"].astype(float)
    teacher = None
    if dataset is not None and dataset.rewards is not None:
        prefs.validate(dataset)
        lengths = prefs["length"]
        returns = np.stack([
            dataset.segment_returns(dataset.lookup(prefs[f"episode_id_{side}"])[0],
                                    prefs[f"start_{side}"], lengths) for side in "ij"])
        teacher = np.where(returns[1] > returns[0], 1.0,
                           np.where(returns[1] < returns[0], 0.0, 0.5))
    lines = []
    names = sorted(set(who))
    for name in names:
        mine = who == name
        line = (f"{name}: {int(mine.sum())} answers, equal {np.mean(y[mine] == 0.5):.0%}")
        if teacher is not None:
            line += ", with the scripted teacher " + _agreement(y[mine], teacher[mine])
        elif dataset is not None:
            line += " (the dataset has no rewards: no scripted teacher to compare)"
        lines.append(line)
    query = prefs["query_id"].astype(str) if "query_id" in prefs.pairs else None
    for a_index, a in enumerate(names):
        for b in names[a_index + 1:]:
            if query is None:
                continue
            ya = dict(zip(query[who == a], y[who == a], strict=True))
            yb = dict(zip(query[who == b], y[who == b], strict=True))
            both = sorted(ya.keys() & yb.keys())
            if both:
                lines.append(f"{a} with {b}: " + _agreement(np.array([ya[q] for q in both]),
                                                            np.array([yb[q] for q in both])))
            else:
                lines.append(f"{a} with {b}: no query answered by both")
    return lines


def _agreement(a: np.ndarray, b: np.ndarray) -> str:
    decided = (a != 0.5) & (b != 0.5)
    text = f"{np.mean(a == b):.0%} of {len(a)}"
    if decided.any():
        text += f" (decided pairs {np.mean(a[decided] == b[decided]):.0%} of {decided.sum()})"
    return text

"""Importing Preference Transformer / Uni-RLHF labels."""

import os
import pickle

import numpy as np
import pytest

from oppo_sb import OPPOError
from oppo_sb.convert import from_global_indices, read_label_file, safe_unpickle


def _pt_folder(path, first, second, labels):
    path.mkdir()
    (path / "indices_num3").write_bytes(pickle.dumps(np.asarray(first)))
    (path / "indices_2_num3").write_bytes(pickle.dumps(np.asarray(second)))
    (path / "label_human").write_bytes(pickle.dumps(list(labels)))
    return path


def test_pt_folder_maps_global_indices_to_episodes(dataset, tmp_path):
    off = dataset.offsets
    first = [0, off[2] + 3, off[5] + 10]
    second = [off[1] + 1, 7, off[3]]
    folder = _pt_folder(tmp_path / "pt", first, second, [0, 1, -1])
    prefs = from_global_indices(dataset, *read_label_file(folder), length=5)
    assert prefs["episode_id_i"].tolist() == [0, 2, 5]
    assert prefs["start_i"].tolist() == [0, 3, 10]
    assert prefs["episode_id_j"].tolist() == [1, 0, 3]
    assert prefs["start_j"].tolist() == [1, 7, 0]
    assert prefs["y"].tolist() == [0.0, 1.0, 0.5]
    assert prefs.metadata["source"] == "human"


def test_uni_rlhf_style_npz(dataset, tmp_path):
    np.savez(tmp_path / "labels.npz", start_indices=np.array([0, 5]),
             start_indices_2=np.array([50, 60]), human_label=np.array([1, 0]))
    prefs = from_global_indices(dataset, *read_label_file(tmp_path / "labels.npz"), length=4)
    assert prefs["y"].tolist() == [1.0, 0.0] and prefs["episode_id_j"].tolist() == [1, 1]


def test_segments_crossing_an_episode_end_are_named(dataset, tmp_path):
    with pytest.raises(OPPOError, match="row 0: start_i \\+ length exceeds"):
        from_global_indices(dataset, np.array([38]), np.array([0]), np.array([1]), length=5)


def test_indices_beyond_the_dataset(dataset):
    with pytest.raises(OPPOError, match="outside the dataset's"):
        from_global_indices(dataset, np.array([10**9]), np.array([0]), np.array([1]), 5)


def test_bad_labels(dataset):
    with pytest.raises(OPPOError, match="label 2.0 is not 0, 1 or -1"):
        from_global_indices(dataset, np.array([0]), np.array([0]), np.array([2]), 5)


def test_malicious_pickle_is_refused():
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    with pytest.raises(OPPOError, match="refusing to unpickle"):
        safe_unpickle(pickle.dumps(Evil()))

"""Importing Preference Transformer / Uni-RLHF labels."""

import os
import pickle

import numpy as np
import pytest

from oppo_sb import OPPOError
from oppo_sb.label_import import from_global_indices, read_label_file, safe_unpickle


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


def test_one_hot_label_rows_read_as_p_of_the_second(dataset, tmp_path):
    starts = {"start_indices": np.array([0, 5, 10]), "start_indices_2": np.array([50, 60, 70])}
    np.savez(tmp_path / "labels.npz", **starts,
             human_label=np.array([[1, 0], [0, 1], [0.5, 0.5]]))
    prefs = from_global_indices(dataset, *read_label_file(tmp_path / "labels.npz"), length=4)
    assert prefs["y"].tolist() == [0.0, 1.0, 0.5]
    for labels, message in ((np.array([[1, 1], [0, 1], [1, 0]]), r"label row 0 \(\[1.0, 1.0\]\) "
                             "is not one-hot"),
                            (np.zeros((3, 3)), r"labels of shape \(3, 3\); expected one per")):
        np.savez(tmp_path / "labels.npz", **starts, human_label=labels)
        with pytest.raises(OPPOError, match=message):
            read_label_file(tmp_path / "labels.npz")


def test_segments_crossing_an_episode_end_are_named(dataset, tmp_path):
    with pytest.raises(OPPOError, match="row 0 \\(0-based\\): start_i \\+ length exceeds"):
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


def _imitation_pickle(path, dataset, pairs, preferences):
    """A pickle laid out as imitation's PreferenceDataset.save writes it."""
    import sys
    import types as pytypes

    mods = {}
    for name in ("imitation", "imitation.data", "imitation.data.types", "imitation.algorithms",
                 "imitation.algorithms.preference_comparisons"):
        mods[name] = pytypes.ModuleType(name)

    class TrajectoryWithRew:
        pass

    class PreferenceDataset:
        pass

    TrajectoryWithRew.__module__ = "imitation.data.types"
    PreferenceDataset.__module__ = "imitation.algorithms.preference_comparisons"
    TrajectoryWithRew.__qualname__ = "TrajectoryWithRew"
    PreferenceDataset.__qualname__ = "PreferenceDataset"
    mods["imitation.data.types"].TrajectoryWithRew = TrajectoryWithRew
    mods["imitation.algorithms.preference_comparisons"].PreferenceDataset = PreferenceDataset
    saved = {k: sys.modules.get(k) for k in mods}
    sys.modules.update(mods)
    try:
        def fragment(pos, start, n):
            f = TrajectoryWithRew()
            lo = dataset.offsets[pos] + start
            f.obs = dataset.observations[lo:lo + n + 1].astype(np.float64)
            f.acts = dataset.actions[lo:lo + n]
            f.rews = dataset.rewards[lo:lo + n]
            f.infos, f.terminal = None, False
            return f
        ds = PreferenceDataset()
        ds.fragments1 = [fragment(*p[0]) for p in pairs]
        ds.fragments2 = [fragment(*p[1]) for p in pairs]
        ds.preferences = np.asarray(preferences, dtype=np.float32)
        ds.max_size = None
        path.write_bytes(pickle.dumps(ds))
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k)
            else:
                sys.modules[k] = v


def test_imitation_preference_dataset(dataset, tmp_path):
    from oppo_sb.label_import import from_imitation
    _imitation_pickle(tmp_path / "prefs.pkl", dataset,
                      [((1, 4, 6), (3, 0, 6)), ((7, 20, 6), (2, 33, 6))], [1.0, 0.0])
    prefs = from_imitation(dataset, tmp_path / "prefs.pkl")
    assert prefs["episode_id_i"].tolist() == [1, 7] and prefs["start_i"].tolist() == [4, 20]
    assert prefs["episode_id_j"].tolist() == [3, 2] and prefs["start_j"].tolist() == [0, 33]
    assert prefs["length"].tolist() == [6, 6]
    assert prefs["y"].tolist() == [0.0, 1.0]  # imitation: P(fragment 1 preferred)


def test_imitation_fragment_from_another_dataset(dataset, tmp_path):
    from oppo_sb.label_import import from_imitation
    _imitation_pickle(tmp_path / "prefs.pkl", dataset, [((1, 4, 6), (3, 0, 6))], [1.0])
    other = type(dataset)([o + 1.0 for o in np.split(dataset.observations,
                                                     dataset.offsets[1:-1])],
                          np.split(dataset.actions, dataset.offsets[1:-1]))
    with pytest.raises(OPPOError, match="pair 0: fragment i matches no segment"):
        from_imitation(other, tmp_path / "prefs.pkl")

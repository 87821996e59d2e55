import json

import numpy as np
import pytest

from oppo_sb import OPPOError, PreferenceSet, scripted_preferences


def test_round_trips_through_a_folder_and_a_zip(prefs, dataset, tmp_path):
    for target in (tmp_path / "prefs", tmp_path / "prefs.zip"):
        prefs.save(target)
        loaded = PreferenceSet.load(target)
        assert loaded.metadata == prefs.metadata
        for column, values in prefs.pairs.items():
            assert np.array_equal(loaded[column], values)
        loaded.validate(dataset)


def test_metadata_follows_the_format(prefs, dataset, tmp_path):
    prefs.save(tmp_path / "p")
    meta = json.loads((tmp_path / "p" / "metadata.json").read_text())
    assert meta["format"] == "oppo-prefs" and meta["version"] == 1
    assert meta["dataset_total_episodes"] == dataset.num_episodes
    assert meta["dataset_total_steps"] == dataset.num_steps
    assert meta["source"] == "scripted" and meta["teacher"]["num_queries"] == 60
    header = (tmp_path / "p" / "pairs.csv").read_text().splitlines()[0]
    assert header.startswith("episode_id_i,start_i,episode_id_j,start_j,length,y")


def test_reads_npz_pairs_without_pickle(prefs, dataset, tmp_path):
    prefs.save(tmp_path / "p")
    (tmp_path / "p" / "pairs.csv").unlink()
    annotators = ["ann-a", "b"] * (len(prefs["y"]) // 2)
    np.savez(tmp_path / "p" / "pairs.npz", **prefs.pairs,
             annotator_id=np.asarray(annotators, dtype=str))
    loaded = PreferenceSet.load(tmp_path / "p")
    assert np.array_equal(loaded["y"], prefs["y"])
    assert loaded["annotator_id"].tolist() == annotators
    # pandas' string columns come out of .to_numpy() as Python objects: the column is named
    np.savez(tmp_path / "p" / "pairs.npz", **prefs.pairs,
             annotator_id=np.asarray(annotators, dtype=object))
    with pytest.raises(OPPOError, match="column 'annotator_id' holds Python objects.*dtype=str"):
        PreferenceSet.load(tmp_path / "p")


def test_scripted_labels_follow_true_returns(dataset):
    p = scripted_preferences(dataset, num_queries=200, segment_len=5, seed=1)
    def seg_return(side, k):
        pos = dataset.position(p[f"episode_id_{side}"][k])
        start = dataset.offsets[pos] + p[f"start_{side}"][k]
        return dataset.rewards[start:start + 5].sum()
    for k in range(200):
        assert p["y"][k] == float(seg_return("j", k) > seg_return("i", k))


def test_a_horizon_scores_the_steps_after_the_start_cut_at_the_episode_end(dataset):
    p = scripted_preferences(dataset, num_queries=300, segment_len=5, seed=1, horizon=30,
                             gamma=0.99)
    assert p.metadata["teacher"]["horizon"] == 30 and (p["length"] == 5).all()

    def horizon_return(side, k):
        pos = dataset.position(p[f"episode_id_{side}"][k])
        start = p[f"start_{side}"][k]
        end = min(start + 30, dataset.lengths[pos])  # PointGoal episodes last 40 steps
        rewards = dataset.rewards[dataset.offsets[pos] + start:dataset.offsets[pos] + end]
        return float((rewards * 0.99 ** np.arange(len(rewards))).sum())

    expected = [float(horizon_return("j", k) > horizon_return("i", k)) for k in range(300)]
    assert p["y"].tolist() == expected
    own = scripted_preferences(dataset, num_queries=300, segment_len=5, seed=1, gamma=0.99)
    assert not np.array_equal(own["y"], p["y"])  # the horizon changes what is preferred
    same = scripted_preferences(dataset, num_queries=300, segment_len=5, seed=1, gamma=0.99,
                                horizon=5)
    assert np.array_equal(same["y"], own["y"])
    with pytest.raises(OPPOError, match="horizon must be a positive"):
        scripted_preferences(dataset, num_queries=3, segment_len=5, horizon=0)


def test_mistakes_and_ties(dataset):
    clean = scripted_preferences(dataset, num_queries=400, segment_len=5, seed=2)
    noisy = scripted_preferences(dataset, num_queries=400, segment_len=5, seed=2,
                                 mistake_rate=0.25)
    flipped = (clean["y"] != noisy["y"]).mean()
    assert 0.15 < flipped < 0.35
    ties = scripted_preferences(dataset, num_queries=400, segment_len=5, seed=2,
                                tie_threshold=1e9)
    assert (ties["y"] == 0.5).all()


def test_validate_names_the_first_bad_row(prefs, dataset):
    bad = prefs.subset(np.arange(len(prefs)))
    bad.pairs["start_j"][7] = 10_000
    with pytest.raises(OPPOError, match="row 7 \\(0-based\\): start_j \\+ length exceeds"):
        bad.validate(dataset)
    bad = prefs.subset(np.arange(len(prefs)))
    bad.pairs["episode_id_i"][3] = 999
    with pytest.raises(OPPOError,
                       match="row 3 \\(0-based\\): episode_id_i=999 is not in the dataset"):
        bad.validate(dataset)


def test_labels_out_of_range_are_rejected(prefs):
    pairs = {k: v.copy() for k, v in prefs.pairs.items()}
    pairs["y"][5] = 1.5
    with pytest.raises(OPPOError, match="row 5 \\(0-based\\): y must be in"):
        PreferenceSet(pairs, prefs.metadata)


def test_the_split_column_holds_out_its_named_rows_and_refuses_other_names(prefs):
    n = len(prefs)
    marked = np.where(np.arange(n) < 6, " VAL", np.where(np.arange(n) < 10, "None", "train"))
    train, held_out = PreferenceSet({**prefs.pairs, "split": marked}, prefs.metadata
                                    ).train_val_split(0.5, seed=0)
    assert held_out is not None and len(held_out) == 6 and len(train) == n - 6  # null: train
    for name in ("eval", "holdout", "1"):  # read as train before: silently trained on
        with pytest.raises(OPPOError, match=f"row 3 .*split must be train \\(or empty\\) or "
                           f"held out \\(val, valid, validation, test\\), not '{name}'"):
            PreferenceSet({**prefs.pairs, "split": np.where(np.arange(n) == 3, name, "train")},
                          prefs.metadata)


def test_a_set_for_another_dataset_is_rejected(prefs, dataset):
    other = PreferenceSet(dict(prefs.pairs), {**prefs.metadata, "dataset_id": "x/y-v0"})
    with pytest.raises(OPPOError, match="made for dataset 'x/y-v0'"):
        other.validate(dataset)
    other = PreferenceSet(dict(prefs.pairs), {**prefs.metadata, "dataset_total_steps": 1})
    with pytest.raises(OPPOError, match="total_steps"):
        other.validate(dataset)


def test_empty_set_is_rejected(prefs, dataset):
    with pytest.raises(OPPOError, match="empty"):
        prefs.subset(np.zeros(len(prefs), bool)).validate(dataset)


def test_malformed_csv_names_the_line(prefs, tmp_path):
    prefs.save(tmp_path / "p")
    lines = (tmp_path / "p" / "pairs.csv").read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[0], "abc", 1)
    lines.insert(1, "")  # a blank line is skipped, and still counted as the editor counts it
    (tmp_path / "p" / "pairs.csv").write_text("\n".join(lines))
    with pytest.raises(OPPOError, match="line 5: episode_id_i='abc' is not an integer"):
        PreferenceSet.load(tmp_path / "p")
    lines[4] += ",extra"
    (tmp_path / "p" / "pairs.csv").write_text("\n".join(lines))
    width = len(lines[0].split(","))
    with pytest.raises(OPPOError, match=f"line 5 has {width + 1} fields, the header has {width}"):
        PreferenceSet.load(tmp_path / "p")


def test_a_spreadsheets_csv_shows_its_header(prefs, tmp_path):
    """Semicolons (a European spreadsheet's CSV) or capitalised names: the header is quoted."""
    prefs.save(tmp_path / "p")
    text = (tmp_path / "p" / "pairs.csv").read_text()
    for changed in (text.replace(",", ";"), text.replace("episode_id_i", "Episode_ID_i")):
        (tmp_path / "p" / "pairs.csv").write_text(changed)
        with pytest.raises(OPPOError, match=r"lacks column\(s\) episode_id_i.*; its header reads "
                           r"'(episode_id_i;start_i|Episode_ID_i,start_i).*separator a comma"):
            PreferenceSet.load(tmp_path / "p")


def test_unknown_format_version_is_rejected(prefs, tmp_path):
    prefs.save(tmp_path / "p")
    meta = json.loads((tmp_path / "p" / "metadata.json").read_text())
    (tmp_path / "p" / "metadata.json").write_text(json.dumps({**meta, "version": 9}))
    with pytest.raises(OPPOError, match="version 9"):
        PreferenceSet.load(tmp_path / "p")


def test_a_hand_written_metadata_without_source_names_the_field(prefs, tmp_path):
    prefs.save(tmp_path / "p")
    meta = json.loads((tmp_path / "p" / "metadata.json").read_text())
    del meta["source"]
    (tmp_path / "p" / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(OPPOError, match='lacks "source": add "source": "human"'):
        PreferenceSet.load(tmp_path / "p")


def test_save_leaves_no_partial_folder(prefs, tmp_path, disk_full):
    import oppo_sb.preferences as module

    disk_full(module)
    with pytest.raises(OSError):
        prefs.save(tmp_path / "p")
    assert not (tmp_path / "p").exists()

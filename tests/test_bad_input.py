"""Bad input reaching ``learn`` fails with one clear line, before any training happens."""

import numpy as np
import pytest

from oppo_sb import OPPOError, PreferenceSet, TrajectoryDataset, scripted_preferences


def test_empty_preference_set(model, dataset, prefs):
    with pytest.raises(OPPOError, match="preference set is empty"):
        model.learn(dataset, prefs.subset(np.zeros(len(prefs), bool)), total_steps=1)
    assert model.num_timesteps == 0


def test_preferences_for_another_dataset(model, dataset, prefs):
    other = PreferenceSet(dict(prefs.pairs), {**prefs.metadata, "dataset_id": "a/b-v0"})
    with pytest.raises(OPPOError, match="made for dataset 'a/b-v0'"):
        model.learn(dataset, other, total_steps=1)


def test_preference_segments_longer_than_allowed(model, dataset, prefs):
    long = prefs.subset(np.arange(len(prefs)))
    long.pairs["length"][:] = 25
    long.pairs["start_i"][:] = 0
    long.pairs["start_j"][:] = 0
    with pytest.raises(OPPOError, match="exceed max_segment_len=20"):
        model.learn(dataset, long, total_steps=1)


def test_missing_preference_path(model, dataset, tmp_path):
    with pytest.raises(OPPOError, match="does not exist"):
        model.learn(dataset, tmp_path / "nope", total_steps=1)


def test_unknown_dataset_alias(model, prefs):
    with pytest.raises(OPPOError, match="unknown dataset alias 'hopper-mediocre'"):
        model.learn("minari:hopper-mediocre", prefs, total_steps=1)


def test_inf_in_dataset():
    with pytest.raises(OPPOError, match="actions contain NaN or inf"):
        TrajectoryDataset([np.zeros((3, 2))], [np.array([[0.0, np.inf]] * 3)])


def test_wrong_kind_of_dataset(model, prefs):
    with pytest.raises(OPPOError, match="cannot read a dataset from int"):
        model.learn(3, prefs, total_steps=1)


def test_non_integer_steps_and_bad_seeds_are_one_line(env, dataset, prefs):
    from oppo_sb import OPPO
    from tests.conftest import TINY

    with pytest.raises(OPPOError, match="total_steps must be an integer >= 0, got '5'"):
        OPPO(env, config=TINY, seed=0).learn(dataset, prefs, total_steps="5")
    for seed in (-1, 2**32, 1.5):
        with pytest.raises(OPPOError, match="seed must be an integer"):
            OPPO(env, config=TINY, seed=seed)
    with pytest.raises(OPPOError, match="segment_len must be >= 1"):
        scripted_preferences(dataset, 10, segment_len=0)

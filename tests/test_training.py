"""oppo_sb.training.train: data to model file, resumable from its checkpoint bit-exactly."""

import pytest
import torch

from oppo_sb import OPPO, OPPOError
from oppo_sb.training import checkpoint_file, train
from tests.conftest import TINY


class StopError(Exception):
    pass


def test_an_interrupted_run_continues_from_its_checkpoint_bit_exact(dataset, prefs, tmp_path):
    whole = train(dataset, prefs, TINY, 30, tmp_path / "whole.zip", seed=3, device="cpu")
    steps = []

    def interrupt(model, seconds):
        steps.append(model.num_timesteps)
        if model.num_timesteps == 20:
            raise StopError

    out = tmp_path / "run.zip"
    with pytest.raises(StopError):
        train(dataset, prefs, TINY, 30, out, seed=3, device="cpu", checkpoint_every=10,
              after_chunk=interrupt)
    assert steps == [10, 20] and checkpoint_file(out).exists() and not out.exists()
    again = train(dataset, prefs, TINY, 30, out, seed=3, device="cpu", checkpoint_every=10,
                  after_chunk=interrupt)
    assert steps == [10, 20, 30] and again.num_timesteps == 30
    assert out.exists() and not checkpoint_file(out).exists()
    saved = OPPO.load(out)
    for a, b in zip(whole.policy.parameters(), saved.policy.parameters(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(whole.z_star, saved.z_star)


def test_a_checkpoint_of_another_config_is_refused(dataset, prefs, tmp_path):
    out = tmp_path / "run.zip"
    with pytest.raises(StopError):
        train(dataset, prefs, TINY, 20, out, checkpoint_every=10, device="cpu",
              after_chunk=lambda m, s: (_ for _ in ()).throw(StopError))
    with pytest.raises(OPPOError, match="was trained with another config"):
        train(dataset, prefs, TINY.replace(z_dim=6), 20, out, checkpoint_every=10,
              device="cpu")


def test_resume_continues_a_saved_model_to_the_total(dataset, prefs, tmp_path):
    first = train(dataset, prefs, TINY, 10, tmp_path / "a.zip", device="cpu")
    more = train(dataset, prefs, TINY, 25, tmp_path / "b.zip", resume=tmp_path / "a.zip",
                 device="cpu")
    assert first.num_timesteps == 10 and more.num_timesteps == 25
    assert OPPO.load(tmp_path / "b.zip").num_timesteps == 25


def test_labels_of_another_dataset_are_refused_before_anything_is_written(prefs, tmp_path):
    from oppo_sb.envs import toy_dataset

    other = toy_dataset(12, seed=3)  # not the dataset the labels point into
    for steps in (0, 5):  # with no step to take, too
        with pytest.raises(OPPOError, match="made for another version of the dataset"):
            train(other, prefs, TINY, steps, tmp_path / "m")
        assert list(tmp_path.iterdir()) == []

"""The Bradley-Terry reward model and relabelling (the two-step baseline's first step)."""

from __future__ import annotations

import numpy as np
import pytest

from oppo_sb import OPPO, OPPOError, scripted_preferences
from oppo_sb.envs import toy_dataset
from oppo_sb.envs.toy import behaviour_episodes
from oppo_sb.minari_io import as_trajectory_dataset, write_minari
from oppo_sb.reward import RewardModel, relabelled_id


@pytest.fixture(scope="module")
def fitted():
    data = toy_dataset(90, seed=1)
    prefs = scripted_preferences(data, num_queries=400, segment_len=5, seed=1)
    model = RewardModel.for_dataset(data, hidden=(64, 64), seed=0, device="cpu")
    metrics = model.fit(data, prefs, steps=400, batch_size=64, learning_rate=1e-3)
    return data, model, metrics


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def test_learned_reward_ranks_episodes_like_the_true_one(fitted):
    data, model, metrics = fitted
    assert metrics["val_accuracy"] > 0.8
    learned = np.add.reduceat(model.predict(data.observations, data.actions), data.offsets[:-1])
    assert _spearman(learned, data.episode_returns()) > 0.8


def _pair_accuracy(model: RewardModel, data, prefs) -> float:
    returns = []
    for side in ("i", "j"):
        flat = (data.offsets[data.lookup(prefs[f"episode_id_{side}"])[0]][:, None]
                + prefs[f"start_{side}"][:, None] + np.arange(int(prefs["length"][0])))
        r = model.predict(data.observations[flat.ravel()], data.actions[flat.ravel()])
        returns.append(r.reshape(flat.shape).sum(1))
    decided = prefs["y"] != 0.5
    return float(np.mean(((returns[1] > returns[0]) == (prefs["y"] > 0.5))[decided]))


def test_learning_is_what_ranks_fresh_pairs(fitted):
    data, model, _ = fitted
    fresh = scripted_preferences(data, num_queries=300, segment_len=5, seed=7)
    untrained = RewardModel.for_dataset(data, hidden=(64, 64), seed=0, device="cpu")
    trained, before = _pair_accuracy(model, data, fresh), _pair_accuracy(untrained, data, fresh)
    assert trained > 0.9  # seeds 0-2 measured 0.97-0.98
    assert trained > before + 0.15  # the same initial weights: 0.69 (seed 0)
    assert model.accuracy(data, fresh) == pytest.approx(trained, abs=1e-6)  # the public score


def test_save_load_round_trip(fitted, tmp_path):
    data, model, _ = fitted
    path = model.save(tmp_path / "reward")
    loaded = RewardModel.load(path, device="cpu")
    np.testing.assert_array_equal(loaded.predict(data.observations, data.actions),
                                  model.predict(data.observations, data.actions))
    assert loaded.metrics == model.metrics
    with pytest.raises(OPPOError, match="RewardModel.load"):
        OPPO.load(path)


def test_oppo_file_is_not_a_reward_model(trained, tmp_path):
    path = trained.save(tmp_path / "oppo")
    with pytest.raises(OPPOError, match="OPPO.load"):
        RewardModel.load(path)


def test_predict_rejects_wrong_shapes(fitted):
    _, model, _ = fitted
    with pytest.raises(OPPOError, match=r"\(N, 2\)"):
        model.predict(np.zeros((3, 5)), np.zeros((3, 2)))


def test_fit_rejects_a_dataset_of_other_sizes(dataset, prefs):
    other = RewardModel(3, 2, hidden=(8,), device="cpu")
    with pytest.raises(OPPOError, match="for_dataset"):
        other.fit(dataset, prefs, steps=1)


def test_relabel_writes_a_minari_copy_with_learned_rewards(fitted, minari_store):
    _, model, _ = fitted
    ep = behaviour_episodes(12, seed=3)
    terminations = [np.arange(len(a)) == len(a) - 1 for a in ep["actions"]]
    terminations[1][:] = False  # one truncated episode
    write_minari("oppo-sb/pointgoal/source-v0", ep["observations"], ep["actions"], ep["rewards"],
                 env="oppo_sb/PointGoal-v0", terminations=terminations, ref_min_score=-38.0,
                 ref_max_score=-9.0)
    out = model.relabel("minari:oppo-sb/pointgoal/source-v0")
    assert out.id == "oppo-sb/pointgoal/source-rpsi-v0"
    source = as_trajectory_dataset("oppo-sb/pointgoal/source-v0")
    copy = as_trajectory_dataset(out.id)
    np.testing.assert_array_equal(copy.observations, source.observations)
    np.testing.assert_array_equal(copy.actions, source.actions)
    assert copy.ref_scores == (-38.0, -9.0)
    assert copy.rewards.min() == pytest.approx(0.0, abs=1e-6)
    assert copy.rewards.max() == pytest.approx(1.0, abs=1e-6)
    raw = model.predict(source.observations, source.actions)
    assert _spearman(copy.rewards, raw) > 0.999
    episodes = list(out.iterate_episodes())
    assert not episodes[1].terminations.any() and episodes[1].truncations[-1]
    assert episodes[0].terminations[-1]
    assert out.env_spec.id == "oppo_sb/PointGoal-v0"
    with pytest.raises(OPPOError, match="already exists"):
        model.relabel("oppo-sb/pointgoal/source-v0")
    with pytest.raises(OPPOError, match="scale"):
        model.relabel("oppo-sb/pointgoal/source-v0", "x/y-v0", scale="log")


def test_relabelled_id():
    assert relabelled_id("oppo-sb/hopper/medium-v0") == "oppo-sb/hopper/medium-rpsi-v0"
    assert relabelled_id("mine") == "mine-rpsi-v0"

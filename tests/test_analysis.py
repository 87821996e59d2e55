"""What a trained model learned: how much its actions depend on the context."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oppo_sb import OPPO
from oppo_sb.analysis import context_use
from tests.conftest import TINY


def test_a_policy_blind_to_z_scores_every_context_alike(trained, dataset):
    with torch.no_grad():
        trained.policy.context.weight.zero_()
        trained.policy.context.bias.zero_()
    use = context_use(trained, dataset, windows=200)
    assert use.own == pytest.approx(use.shuffled, rel=1e-5)
    assert use.own == pytest.approx(use.episode, rel=1e-5)
    assert use.own == pytest.approx(use.deployed, rel=1e-5)
    assert use.own > 0 and use.action_variance == pytest.approx(
        dataset.actions.var(0).mean(), rel=0.2)  # 200 windows of the dataset's actions


def test_each_context_reaches_the_policy(env, dataset, prefs):
    # PyTorch's init: its windows' embeddings differ enough after 20 steps for this check.
    trained = OPPO(env, config=TINY.replace(init="torch"), seed=0, device="cpu")
    trained.learn(dataset, prefs, total_steps=20, log_interval=0)
    with torch.no_grad():
        trained.policy.context.weight.mul_(50.0)  # make the actions hinge on z
    use = context_use(trained, dataset, windows=200)
    assert use.shuffled != pytest.approx(use.own, rel=1e-3)
    assert use.episode != pytest.approx(use.own, rel=1e-3)
    assert use.deployed != pytest.approx(use.own, rel=1e-3)
    with trained.using_context(np.full(trained.config.z_dim, 3.0, dtype=np.float32)):
        other = context_use(trained, dataset, windows=200)
    assert (other.own, other.shuffled) == (use.own, use.shuffled)  # same windows, same seed
    assert other.deployed != pytest.approx(use.deployed, rel=1e-3)


def test_a_context_that_names_the_episode_serves_every_window_of_it(env, dataset, prefs):
    """z a code of the episode (here its constant first state feature): another window of
    the same episode restores the own-z error exactly, a shuffled window's z does not."""
    from oppo_sb import TrajectoryDataset

    trained = OPPO(env, config=TINY.replace(init="torch"), seed=0, device="cpu")
    trained.learn(dataset, prefs, total_steps=20, log_interval=0)
    rng = np.random.default_rng(0)
    obs = [np.column_stack([np.full(40, e / 4), rng.normal(size=40)]).astype(np.float32)
           for e in range(8)]
    act = [rng.uniform(-1, 1, size=(40, 2)).astype(np.float32) for _ in range(8)]
    data = TrajectoryDataset(obs, act, action_space=trained.action_space)
    with torch.no_grad():
        trained.policy.context.weight.mul_(50.0)  # make the actions hinge on z

    def episode_code(batch, chunk=256):
        first = (batch.states[..., 0] * batch.mask).sum(1) / batch.mask.sum(1)
        return 3 * first[:, None].expand(-1, trained.config.z_dim).contiguous()

    trained._encode_batch = episode_code
    use = context_use(trained, data, windows=200)
    assert use.episode == pytest.approx(use.own, rel=1e-6)
    assert use.shuffled != pytest.approx(use.own, rel=1e-4)  # the control: z does matter


def test_whole_episodes_are_encoded_in_one_pass(trained, dataset):
    from oppo_sb import TrajectoryDataset
    from oppo_sb.errors import OPPOError

    best, worst = dataset.extreme_episodes()
    returns = dataset.episode_returns()
    assert returns[best] == returns.max() and returns[worst] == returns.min()
    steps = 3 * trained.config.max_segment_len
    obs = np.random.default_rng(0).normal(size=(steps, dataset.obs_dim)).astype(np.float32)
    act = np.zeros((steps, dataset.act_dim), np.float32)
    data = TrajectoryDataset([obs, obs[:5]], [act, act[:5]], action_space=trained.action_space)
    short = data.gather(np.array([1]), np.array([0]), np.array([5]))
    np.testing.assert_allclose(trained.encode_episodes(data, [1])[0], trained.encode(short)[0],
                               rtol=1e-5, atol=1e-6)
    # an episode longer than max_segment_len (20 here) is read whole, not cut
    z_long, z_head = trained.encode_episodes(data, [0]), trained.encode(
        data.gather(np.array([0]), np.array([0]), np.array([20])))
    assert z_long.shape == (1, trained.config.z_dim) and not np.allclose(z_long, z_head)
    with pytest.raises(OPPOError, match="episode position 7"):
        trained.encode_episodes(data, [7])


def test_z_star_orders_pairs_by_distance_and_flipped_labels_flip_it(trained, dataset):
    from oppo_sb import PreferenceSet, scripted_preferences
    from oppo_sb.analysis import preference_ordering

    fresh = scripted_preferences(dataset, num_queries=120, segment_len=5, seed=11)
    got = preference_ordering(trained, dataset, fresh, chunk=50)  # three chunks
    z_i, z_j = (trained.encode(side) for side in fresh.segments(dataset, np.arange(len(fresh))))
    z_star = trained.z_star.detach().numpy()
    d_i, d_j = (np.linalg.norm(z - z_star, axis=1) for z in (z_i, z_j))
    y = np.asarray(fresh["y"])
    decided = y != 0.5
    expected = np.mean(np.where(y > 0.5, d_j < d_i, d_i < d_j)[decided])
    assert got.accuracy == pytest.approx(expected, abs=1e-6) and got.pairs == 120
    assert got.ties == int((~decided).sum())
    assert got.z_star_norm == pytest.approx(np.linalg.norm(z_star), rel=1e-5)
    assert got.z_norm == pytest.approx(np.linalg.norm(np.vstack([z_i, z_j]), axis=1).mean(),
                                       rel=1e-4)
    flipped = PreferenceSet({**fresh.pairs, "y": 1.0 - y}, fresh.metadata)
    assert preference_ordering(trained, dataset, flipped).accuracy == pytest.approx(
        1.0 - got.accuracy, abs=1e-6)


def test_every_analysis_refuses_a_dataset_of_another_task(trained, dataset, prefs):
    """A dataset whose steps are sized otherwise than the model's fails in one line naming
    both sizes, not deep in the encoder."""
    from oppo_sb import OPPOError, TrajectoryDataset
    from oppo_sb.analysis import deployment_contexts, preference_ordering, z_space

    cuts = dataset.offsets[1:-1]
    wider = TrajectoryDataset(
        np.split(np.concatenate([dataset.observations, dataset.observations[:, :1]], 1), cuts),
        np.split(dataset.actions, cuts), np.split(dataset.rewards, cuts))
    for analyse in (z_space, deployment_contexts, context_use,
                    lambda m, d: preference_ordering(m, d, prefs)):
        with pytest.raises(OPPOError, match="observations of size 3 and actions of size 2, "
                           "the model 2 and 2; inspect the model on a dataset of its task"):
            analyse(trained, wider)

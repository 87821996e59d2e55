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
    assert use.deployed != pytest.approx(use.own, rel=1e-3)
    with trained.using_context(np.full(trained.config.z_dim, 3.0, dtype=np.float32)):
        other = context_use(trained, dataset, windows=200)
    assert (other.own, other.shuffled) == (use.own, use.shuffled)  # same windows, same seed
    assert other.deployed != pytest.approx(use.deployed, rel=1e-3)

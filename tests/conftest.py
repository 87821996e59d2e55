"""Shared fixtures: the PointGoal toy task and a tiny OPPO configuration."""

from __future__ import annotations

import os

import gymnasium as gym
import pytest

# No test downloads: an id missing from the local store fails at once instead of after the
# Hugging Face client's retries (tests/test_data.py checks the messages of real failures).
os.environ["HF_HUB_OFFLINE"] = "1"

import oppo_sb.envs  # noqa: F401  (registers oppo_sb/PointGoal-v0)
from oppo_sb import OPPO, OPPOConfig, PreferenceSet, TrajectoryDataset, scripted_preferences
from oppo_sb.envs import toy_dataset

TINY = OPPOConfig(context_len=5, batch_size=16, pref_batch_size=16, n_layer=1, embed_dim=16,
                  encoder_heads=2, policy_heads=1, z_dim=4, warmup_steps=10, dropout=0.1,
                  max_timestep=64, max_segment_len=20)


@pytest.fixture(scope="session")
def dataset() -> TrajectoryDataset:
    return toy_dataset(30, seed=0)


@pytest.fixture(scope="session")
def prefs(dataset: TrajectoryDataset) -> PreferenceSet:
    return scripted_preferences(dataset, num_queries=60, segment_len=5, seed=0)


@pytest.fixture()
def env() -> gym.Env:
    return gym.make("oppo_sb/PointGoal-v0")


@pytest.fixture()
def model(env: gym.Env) -> OPPO:
    return OPPO(env, config=TINY, seed=0, device="cpu")


@pytest.fixture()
def trained(model: OPPO, dataset: TrajectoryDataset, prefs: PreferenceSet) -> OPPO:
    return model.learn(dataset, prefs, total_steps=20, log_interval=0)


@pytest.fixture()
def minari_store(tmp_path, monkeypatch):
    """An empty local Minari store for the duration of a test."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


@pytest.fixture()
def disk_full(monkeypatch):
    """Make ``os.replace`` fail in the given module, as a full disk would at the last step
    of an atomic write; a test then checks that nothing half-written is left."""
    def break_replace(module) -> None:
        def boom(*args, **kwargs):
            raise OSError("disk full")

        monkeypatch.setattr(module.os, "replace", boom)

    return break_replace

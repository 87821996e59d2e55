"""Model files: zip + JSON + safetensors, atomic, pickle-free, resumable."""

import json
import pickle
import zipfile

import numpy as np
import pytest
import torch

from oppo_sb import OPPO, OPPOError
from tests.conftest import TINY


def _rollout(model, steps=8):
    rng = np.random.default_rng(5)
    state, actions = None, []
    for _ in range(steps):
        action, state = model.predict(rng.uniform(-1, 1, (3, 2)).astype(np.float32), state)
        actions.append(action)
    return np.stack(actions)


def test_round_trip_gives_bit_identical_predictions(trained, tmp_path):
    path = trained.save(tmp_path / "model")
    assert path.name == "model.zip"
    loaded = OPPO.load(tmp_path / "model")
    assert np.array_equal(_rollout(trained), _rollout(loaded))
    assert loaded.config == trained.config and loaded.num_timesteps == trained.num_timesteps
    assert np.array_equal(loaded.state_mean, trained.state_mean)


def test_round_trip_through_file_objects(trained, tmp_path, dataset):
    import io

    from oppo_sb.reward import RewardModel

    def entries(source):  # the archive's files (its entries' time stamps aside)
        with zipfile.ZipFile(source) as zf:
            return {name: zf.read(name) for name in zf.namelist()}

    buffer = io.BytesIO()
    assert trained.save(buffer) is None
    assert entries(buffer) == entries(trained.save(tmp_path / "m.zip"))
    buffer.seek(0)
    assert np.array_equal(_rollout(trained), _rollout(OPPO.load(buffer)))
    with open(tmp_path / "m.zip", "rb") as fh:
        assert np.array_equal(_rollout(trained), _rollout(OPPO.load(fh)))
    with pytest.raises(OPPOError, match=r"the model file object .*bad.zip is corrupt"):
        (tmp_path / "bad.zip").write_bytes(b"PK\x03\x04 nonsense")
        with open(tmp_path / "bad.zip", "rb") as fh:
            OPPO.load(fh)
    with pytest.raises(OPPOError, match="the model file object is corrupt or truncated"):
        OPPO.load(io.BytesIO(buffer.getvalue()[:100]))
    reward = RewardModel(dataset.obs_dim, dataset.act_dim, hidden=(8,), seed=0, device="cpu")
    saved = io.BytesIO()
    reward.save(saved)
    saved.seek(0)
    assert RewardModel.load(saved).hidden == reward.hidden


def test_file_layout_is_json_and_safetensors(trained, tmp_path):
    path = trained.save(tmp_path / "m.zip")
    with zipfile.ZipFile(path) as zf:
        assert sorted(zf.namelist()) == ["data", "optimizer.safetensors", "weights.safetensors"]
        data = json.loads(zf.read("data"))
    assert data["format_version"] == 1 and data["config"]["z_dim"] == TINY.z_dim
    assert data["observation_space"]["shape"] == [2] and len(data["state_mean"]) == 2


def test_load_never_unpickles(trained, tmp_path, monkeypatch):
    path = trained.save(tmp_path / "m.zip")

    def forbidden(*args, **kwargs):
        raise AssertionError("pickle used")

    monkeypatch.setattr(pickle, "loads", forbidden)
    monkeypatch.setattr(pickle, "load", forbidden)
    monkeypatch.setattr(pickle, "Unpickler", forbidden)
    OPPO.load(path)


def test_resumed_run_equals_an_uninterrupted_one(env, dataset, prefs, tmp_path):
    straight = OPPO(env, config=TINY, seed=1).learn(dataset, prefs, 20, log_interval=0)
    first = OPPO(env, config=TINY, seed=1).learn(dataset, prefs, 10, log_interval=0)
    first.save(tmp_path / "half.zip")
    resumed = OPPO.load(tmp_path / "half.zip")
    resumed.learn(dataset, prefs, 10, log_interval=0, reset_num_timesteps=False)
    assert resumed.num_timesteps == 20
    for a, b in zip(straight.policy.parameters(), resumed.policy.parameters(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(straight.z_star, resumed.z_star)


def test_a_failed_save_leaves_no_file(trained, tmp_path, disk_full):
    import oppo_sb.save_util as module

    disk_full(module)
    with pytest.raises(OSError):
        trained.save(tmp_path / "m.zip")
    assert list(tmp_path.iterdir()) == []


def test_save_over_an_existing_file_replaces_it(trained, tmp_path):
    path = tmp_path / "m.zip"
    path.write_bytes(b"old")
    trained.save(path)
    assert OPPO.load(path).num_timesteps == trained.num_timesteps


def test_truncated_file_is_rejected(trained, tmp_path):
    path = trained.save(tmp_path / "m.zip")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(OPPOError, match="corrupt or truncated"):
        OPPO.load(path)


def test_an_sb3_model_file_is_named_as_one(env, tmp_path):
    from stable_baselines3 import PPO

    PPO("MlpPolicy", env, n_steps=16, batch_size=16).save(tmp_path / "ppo.zip")
    with pytest.raises(OPPOError, match=r"is a stable-baselines3 model file \(policy.pth\), not "
                       r"an oppo-sb one; load it with its own class"):
        OPPO.load(tmp_path / "ppo.zip")


def _rewrite_entry(path, name, change):
    """Rewrite one entry of a model zip through ``change(bytes) -> bytes`` (valid CRCs)."""
    with zipfile.ZipFile(path) as zf:
        entries = {n: zf.read(n) for n in zf.namelist()}
    entries[name] = change(entries[name])
    with zipfile.ZipFile(path, "w") as zf:
        for entry, data in entries.items():
            zf.writestr(entry, data)


def test_tampered_weights_are_rejected(trained, tmp_path):
    path = trained.save(tmp_path / "m.zip")
    _rewrite_entry(path, "weights.safetensors", lambda b: b[:10] + b"\xff" * 10 + b[20:])
    with pytest.raises(OPPOError, match="corrupt weights"):
        OPPO.load(path)


@pytest.mark.parametrize("where", [0.02, 0.1, 0.5, 0.9])
def test_flipped_bytes_fail_cleanly(trained, tmp_path, where):
    path = trained.save(tmp_path / "m.zip")
    raw = bytearray(path.read_bytes())
    raw[int(len(raw) * where)] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(OPPOError, match="corrupt|damaged|not an oppo-sb"):
        OPPO.load(path)


def test_unknown_format_version_is_rejected(trained, tmp_path):
    path = trained.save(tmp_path / "m.zip")
    _rewrite_entry(path, "data", lambda b: json.dumps({**json.loads(b),
                                                       "format_version": 99}).encode())
    with pytest.raises(OPPOError, match="format version 99"):
        OPPO.load(path)


def test_not_a_model_file(tmp_path):
    (tmp_path / "x.zip").write_text("hello")
    with pytest.raises(OPPOError, match="corrupt or truncated"):
        OPPO.load(tmp_path / "x.zip")
    with pytest.raises(OPPOError, match="does not exist"):
        OPPO.load(tmp_path / "missing.zip")


def test_a_model_file_of_version_0_1_still_loads_and_acts_the_same():
    """tests/data/oppo-0.1-model.zip: TINY, 30 steps on toy_dataset(20) with 40 scripted
    pairs, seed 0; the actions are a plain predict loop from PointGoal reset(seed=3)."""
    from pathlib import Path

    import gymnasium as gym

    from oppo_sb import OPPO

    here = Path(__file__).parent / "data"
    model = OPPO.load(here / "oppo-0.1-model.zip", device="cpu")
    expected = np.load(here / "oppo-0.1-actions.npy")
    env = gym.make("oppo_sb/PointGoal-v0")
    obs, _ = env.reset(seed=3)
    for step, want in enumerate(expected):
        action, _ = model.predict(obs)
        np.testing.assert_allclose(action, want, rtol=1e-5, atol=1e-6, err_msg=f"step {step}")
        obs, *_ = env.step(action)


def test_saved_files_follow_the_umask(trained, tmp_path):
    import os

    path = trained.save(tmp_path / "m.zip")
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask

"""Importing robomimic's HDF5 layout into Minari (no robosuite needed)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from oppo_sb import OPPOError
from oppo_sb.envs.manipulation import OBS_KEYS
from oppo_sb.envs.robomimic import import_robomimic
from oppo_sb.minari_io import as_trajectory_dataset

SIZES = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}


def write_robomimic(path, lengths, env_name="Lift", masks=None, object_size=None):
    rng = np.random.default_rng(0)
    sizes = {**SIZES, "object": object_size or (14 if env_name == "PickPlaceCan" else 10)}
    demos = {}
    with h5py.File(path, "w") as fh:
        data = fh.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": env_name, "type": 1,
                                             "env_kwargs": {"control_freq": 20}})
        for k, n in enumerate(lengths):
            g = data.create_group(f"demo_{k}")
            g.attrs["num_samples"] = n
            obs = {key: rng.normal(size=(n + 1, d)).astype(np.float32)
                   for key, d in sizes.items()}
            for key, values in obs.items():
                g.create_dataset(f"obs/{key}", data=values[:-1])
                g.create_dataset(f"next_obs/{key}", data=values[1:])
            g.create_dataset("obs/robot0_joint_pos", data=np.zeros((n, 7)))  # ignored
            g.create_dataset("actions", data=rng.uniform(-1, 1, (n, 7)))
            rewards = np.zeros(n)
            rewards[-1] = 1.0
            g.create_dataset("rewards", data=rewards)
            g.create_dataset("dones", data=rewards.astype(np.int64))
            demos[k] = obs
        for key, members in (masks or {}).items():
            fh.create_dataset(f"mask/{key}", data=np.array(members, dtype="S"))
    return demos


def test_import_matches_the_file(tmp_path, minari_store):
    # demo_10 sorts after demo_2: episode order follows the numbers, not the names
    demos = write_robomimic(tmp_path / "lift.hdf5", [5, 7, 6, 4, 5, 5, 5, 5, 5, 5, 8],
                            masks={"better": ["demo_0", "demo_10"], "worse": ["demo_2"]})
    dataset = import_robomimic(tmp_path / "lift.hdf5", "oppo-sb/lift/test-v0")
    assert dataset.total_episodes == 11 and dataset.total_steps == sum(
        [5, 7, 6, 4, 5, 5, 5, 5, 5, 5, 8])
    episodes = list(dataset.iterate_episodes())
    last = episodes[10]
    expected = np.concatenate([demos[10][k] for k in OBS_KEYS], 1)
    np.testing.assert_allclose(last.observations, expected)  # T+1 rows: next_obs closes it
    assert last.rewards[-1] == 1.0 and last.truncations[-1] and not last.terminations.any()
    assert dataset.spec.env_spec.id == "oppo_sb/Lift-v0"
    description = dataset.storage.metadata["description"]
    assert '"better": [0, 10]' in description and '"worse": [2]' in description
    data = as_trajectory_dataset("oppo-sb/lift/test-v0")
    assert data.obs_dim == 19 and data.act_dim == 7


@pytest.mark.parametrize("change, message", [
    ({"env_name": "Door"}, "knows Lift, PickPlaceCan"),
    ({"drop": "obs/object"}, "lacks object"),
    ({"object_size": 14}, "should have 19 values"),
])
def test_bad_files_are_one_line_errors(tmp_path, minari_store, change, message):
    path = tmp_path / "bad.hdf5"
    write_robomimic(path, [4, 4], env_name=change.get("env_name", "Lift"),
                    object_size=change.get("object_size"))
    if "drop" in change:
        with h5py.File(path, "a") as fh:
            del fh["data/demo_1"][change["drop"]]
    with pytest.raises(OPPOError, match=message):
        import_robomimic(path, "oppo-sb/lift/bad-v0")
    (tmp_path / "not.hdf5").write_text("hello")
    with pytest.raises(OPPOError, match="cannot read"):
        import_robomimic(tmp_path / "not.hdf5", "oppo-sb/lift/bad-v0")


def test_cli_import(tmp_path, minari_store):
    from typer.testing import CliRunner

    from oppo_sb.cli.main import app

    write_robomimic(tmp_path / "can.hdf5", [4, 6], env_name="PickPlaceCan")
    out = CliRunner().invoke(app, ["datasets", "import-robomimic", str(tmp_path / "can.hdf5"),
                                   "--id", "oppo-sb/can/test-v0"])
    assert out.exit_code == 0, out.output
    assert "2 episodes, 10 steps (env oppo_sb/Can-v0)" in out.output

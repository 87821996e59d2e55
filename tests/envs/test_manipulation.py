"""robosuite's Lift and Can as gymnasium environments (needs robosuite, see the README)."""

from __future__ import annotations

import importlib.util

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import oppo_sb.envs  # noqa: F401  (registers the ids)
from oppo_sb import OPPOError
from oppo_sb.envs import manipulation


def test_ids_are_registered_without_robosuite():
    for task in ("Lift", "Can"):
        assert gym.spec(f"oppo_sb/{task}-v0").max_episode_steps == manipulation.HORIZON


def test_missing_robosuite_names_the_install(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_robosuite(name, *args, **kwargs):
        if name == "robosuite":
            raise ImportError(name=name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_robosuite)
    with pytest.raises(OPPOError, match="--no-deps robosuite==1.5.2"):
        manipulation.import_robosuite()


needs_robosuite = pytest.mark.skipif(importlib.util.find_spec("robosuite") is None,
                                     reason="robosuite is an optional extra (see the README)")


@needs_robosuite
@pytest.mark.parametrize("task", ["Lift", "Can"])
def test_env_checker_spaces_and_seeding(task):
    size = manipulation.OBS_SIZES[task]
    env = gym.make(f"oppo_sb/{task}-v0")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == (size,) and env.action_space.shape == (7,)
    first, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    other, _ = env.reset(seed=4)
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, other)


@needs_robosuite
def test_horizon_truncates_and_success_is_reported():
    env = gym.make("oppo_sb/Lift-v0", max_episode_steps=30)
    env.reset(seed=0)
    truncations = []
    for _ in range(30):
        _, reward, terminated, truncated, info = env.step(np.zeros(7))
        assert not terminated and info["success"] is False and 0 <= reward <= 1
        truncations.append(truncated)
    assert truncations == [False] * 29 + [True]


@needs_robosuite
def test_scripted_lift_demos_depend_on_proficiency():
    from oppo_sb.envs.demos import scripted_demos

    proficient = scripted_demos("Lift", 3, "proficient", seed=0)
    mixed = scripted_demos("Lift", 6, "mixed", seed=0)
    assert all(proficient["success"])  # measured: 6 of 6 with seed 0
    assert np.mean(mixed["success"]) < 1.0  # the noisier operators fail some
    assert mixed["skills"][:3] == [0.05, 0.3, 0.8]
    for obs, act in zip(proficient["observations"], proficient["actions"], strict=True):
        assert len(obs) == len(act) + 1 and np.abs(act).max() <= 1


@needs_robosuite
def test_scripted_can_demo_succeeds_and_records(minari_store, tmp_path):
    from typer.testing import CliRunner

    from oppo_sb.cli.main import app

    checkpoint = tmp_path / "can.npz"
    out = CliRunner().invoke(app, ["datasets", "demos", "Can", "--episodes", "1",
                                   "--checkpoint", str(checkpoint)])
    assert out.exit_code == 0, out.output
    assert "oppo-sb/can/proficient-v0: 1 episodes" in out.output and "success 100%" in out.output
    assert not checkpoint.exists()  # the dataset is written: nothing left to resume


@needs_robosuite
def test_lift_end_to_end_through_the_cli(tmp_path, minari_store):
    """Demonstrations -> scripted labels (task progress) -> OPPO -> success rate."""
    from typer.testing import CliRunner

    from oppo_sb.cli.main import app

    runner = CliRunner()
    steps = [("datasets", "demos", "Lift", "--proficiency", "mixed", "--episodes", "4"),
             ("label", "minari:oppo-sb/lift/mixed-v0", "--queries", "40", "--segment-len",
              "10", "-o", str(tmp_path / "prefs")),
             ("train", "--dataset", "minari:oppo-sb/lift/mixed-v0", "-p", str(tmp_path / "prefs"),
              "--steps", "10", "-o", str(tmp_path / "lift.zip"), "--eval-episodes", "1",
              "--context-len", "5", "--n-layer", "1", "--embed-dim", "16", "--z-dim", "4",
              "--batch-size", "8", "--pref-batch-size", "8", "--max-timestep", "512")]
    for args in steps:
        out = runner.invoke(app, list(args))
        assert out.exit_code == 0, out.output
    assert "success rate" in out.output and "policy under z*" in out.output


def test_demos_refuse_an_existing_id_before_simulating(minari_store, monkeypatch):
    from oppo_sb.envs.demos import record_demos
    from oppo_sb.minari_io import write_minari

    write_minari("oppo-sb/lift/taken-v0", [np.zeros((2, 2))], [np.zeros((1, 2))], [np.zeros(1)],
                 env="oppo_sb/PointGoal-v0")
    monkeypatch.setattr(gym, "make", lambda *a, **k: pytest.fail("simulated anyway"))
    with pytest.raises(OPPOError, match="already exists locally"):
        record_demos("Lift", 5, dataset_id="oppo-sb/lift/taken-v0")


@needs_robosuite
def test_an_interrupted_recording_resumes_with_the_same_data(tmp_path):
    from oppo_sb.envs.demos import scripted_demos

    straight = scripted_demos("Lift", 2, seed=1)
    checkpoint = tmp_path / "lift.npz"
    scripted_demos("Lift", 1, seed=1, checkpoint=checkpoint, checkpoint_every=1)
    resumed = scripted_demos("Lift", 2, seed=1, checkpoint=checkpoint)  # a new robot
    assert resumed["success"] == straight["success"] and len(resumed["actions"]) == 2
    for key in ("observations", "actions", "rewards"):  # the noise stream carried on
        assert all(np.array_equal(a, b) for a, b in zip(resumed[key], straight[key],
                                                         strict=True))


def test_a_checkpoint_of_another_recording_or_a_broken_one_is_refused(tmp_path, monkeypatch,
                                                                     minari_store):
    from oppo_sb.envs import demos

    monkeypatch.setattr(gym, "make", lambda *a, **k: pytest.fail("built a robot anyway"))
    checkpoint = tmp_path / "can.npz"
    empty = {k: [] for k in ("observations", "actions", "rewards", "success", "skills")}
    demos._save_checkpoint(checkpoint, {"task": "Can", "proficiency": "mixed", "seed": 0},
                           empty, np.random.default_rng(0))
    with pytest.raises(OPPOError, match="holds demonstrations of .*'Can'.*pass the same"):
        demos.scripted_demos("Lift", 5, "mixed", seed=0, checkpoint=checkpoint)
    checkpoint.write_bytes(b"not an npz")
    with pytest.raises(OPPOError, match="not a demonstration checkpoint.*delete it"):
        demos.scripted_demos("Can", 5, "mixed", seed=0, checkpoint=checkpoint)
    with pytest.raises(OPPOError, match="not a demonstration checkpoint.*delete it"):
        demos.record_demos("Can", 5, "mixed", seed=0, checkpoint=checkpoint)

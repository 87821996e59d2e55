"""The local D4RL-style builder, on PointGoal with a tiny budget (seconds)."""

import minari
import numpy as np
import pytest

from oppo_sb import OPPOError
from oppo_sb.data import TrajectoryDataset
from oppo_sb.envs.build import Budget, Builder

TINY_BUDGET = Budget(max_train_steps=6000, eval_every=500, eval_episodes=3, medium_steps=400,
                     random_steps=200, net_arch=(32, 32))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("build")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
    messages = []
    builder = Builder("pointgoal", TINY_BUDGET, seed=0, workdir=root / "work",
                      progress=messages.append)
    out = builder.build()
    yield builder, out, messages, root
    mp.undo()


def test_builds_three_minari_datasets(built):
    _, out, _, _ = built
    assert set(out) == {"medium", "medium-replay", "random"}
    ids = set(minari.list_local_datasets())
    assert {"oppo-sb/pointgoal/medium-v0", "oppo-sb/pointgoal/medium-replay-v0",
            "oppo-sb/pointgoal/random-v0"} <= ids
    medium = minari.load_dataset("oppo-sb/pointgoal/medium-v0")
    metadata = medium.storage.metadata
    assert medium.total_steps >= 400 and metadata["ref_max_score"] == -9.0
    assert metadata["ref_min_score"] == -38.0 and "Recipe" in metadata["description"]
    read = TrajectoryDataset.from_minari(medium)
    by_id = TrajectoryDataset.from_minari("oppo-sb/pointgoal/medium-v0")  # an id reads the same
    assert by_id.num_steps == read.num_steps == medium.total_steps
    np.testing.assert_array_equal(by_id.actions, read.actions)
    with pytest.raises(OPPOError, match="pass a minari.MinariDataset"):
        TrajectoryDataset.from_minari(3)


def test_stops_once_the_policy_is_medium(built):
    builder, _, messages, _ = built
    state = builder._state()
    assert state.medium_reached and state.evaluations[-1][1] >= builder.target
    assert all(score < builder.target for _, score in state.evaluations[:-1])
    assert any("medium target" in m for m in messages)


def test_medium_replay_is_what_training_saw(built):
    builder, out, _, _ = built
    replay = out["medium-replay"]
    assert replay.total_steps <= builder._state().trained_steps
    # only the episodes under way in each of the n_envs training envs are cut
    assert replay.total_steps > builder._state().trained_steps - 40 * TINY_BUDGET.n_envs


def test_an_interrupted_build_resumes(built, tmp_path, monkeypatch):
    builder, _, _, root = built
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "store"))
    again = Builder("pointgoal", TINY_BUDGET, seed=0, workdir=root / "work")
    agent, replay, state = again.train_to_medium()  # nothing left to train
    assert state.trained_steps == builder._state().trained_steps
    assert len(replay) > 0
    assert agent.num_timesteps == state.trained_steps
    # PPO's observation normalisation comes back with it (fresh statistics are 0 / 1)
    assert not list((root / "work").glob("*.tmp*"))  # every checkpoint file renamed into place
    assert [p.name for p in (root / "work").glob("checkpoint-*")] == [state.checkpoint]
    stats = np.load(root / "work" / state.checkpoint / "normalisation.npz")
    restored = agent.get_vec_normalize_env().obs_rms
    assert not np.allclose(stats["obs_rms_mean"], 0) and not np.allclose(stats["obs_rms_var"], 1)
    assert np.array_equal(restored.mean, stats["obs_rms_mean"])
    assert np.array_equal(restored.var, stats["obs_rms_var"])


def test_an_interrupted_checkpoint_leaves_the_previous_one_in_use(built, tmp_path,
                                                                     monkeypatch):
    import shutil
    from dataclasses import replace

    import oppo_sb.envs.build as build

    _, _, _, root = built
    shutil.copytree(root / "work", tmp_path / "work")
    builder = Builder("pointgoal", TINY_BUDGET, seed=0, workdir=tmp_path / "work")
    agent, replay, state = builder.train_to_medium()

    def crash(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(build, "_save_episodes", crash)  # after the agent, before the state
    later = replace(state, trained_steps=state.trained_steps + 500, evaluations=[])
    with pytest.raises(KeyboardInterrupt):
        builder._checkpoint(agent, later, replay)
    assert builder._state() == state  # the complete checkpoint is still the one in use
    monkeypatch.undo()
    again, _, resumed = builder.train_to_medium()
    assert resumed == state and again.num_timesteps == state.trained_steps
    builder._checkpoint(agent, later, replay)  # a checkpoint replaces the half-written one
    assert [p.name for p in (tmp_path / "work").glob("checkpoint-*")] == [later.checkpoint]
    assert builder._state().trained_steps == later.trained_steps


def test_a_state_file_of_another_layout_is_refused_in_one_line(built, tmp_path):
    import json

    _, _, _, root = built
    state = json.loads((root / "work" / "state.json").read_text())
    del state["checkpoint"]  # no released version wrote this layout
    (tmp_path / "state.json").write_text(json.dumps(state))
    builder = Builder("pointgoal", TINY_BUDGET, seed=0, workdir=tmp_path)
    with pytest.raises(OPPOError, match="is not a build state of this oppo-sb; delete"):
        builder.train_to_medium()


def test_sac_behaviour_policy(tmp_path, monkeypatch):
    from dataclasses import replace
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "store"))
    budget = replace(TINY_BUDGET, algorithm="sac", n_envs=4, learning_starts=200)
    builder = Builder("pointgoal", budget, seed=0, workdir=tmp_path / "w")
    out = builder.build(["medium"])
    assert builder._state().medium_reached
    assert "SB3 SAC" in out["medium"].storage.metadata["description"]
    assert (tmp_path / "w" / builder._state().checkpoint / "replay_buffer.pkl").exists()
    with pytest.raises(OPPOError, match="unknown behaviour algorithm 'td3'; choose ppo or sac"):
        Builder("pointgoal", replace(TINY_BUDGET, algorithm="td3"))
    # the SAC checkpoint is not resumed by PPO
    with pytest.raises(OPPOError, match="holds a SAC build; resume it with --algorithm sac"):
        Builder("pointgoal", TINY_BUDGET, seed=0, workdir=tmp_path / "w").train_to_medium()


def test_each_task_has_its_behaviour_algorithm(tmp_path):
    assert Builder("hopper", workdir=tmp_path).algorithm == "ppo"
    assert Builder("halfcheetah", workdir=tmp_path).algorithm == "sac"
    assert Builder("halfcheetah", Budget(algorithm="ppo"), workdir=tmp_path).algorithm == "ppo"


def test_a_budget_too_small_for_medium(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "store"))
    small = Budget(max_train_steps=100, eval_every=100, eval_episodes=1,
                   net_arch=(8,))
    with pytest.raises(OPPOError, match="did not reach medium.*raise the budget"):
        Builder("pointgoal", small, workdir=tmp_path / "w").build(["medium"])


def test_unknown_task_and_env(tmp_path):
    from oppo_sb.minari_io import Task
    with pytest.raises(OPPOError, match="unknown task 'ant'"):
        Builder("ant")
    with pytest.raises(OPPOError, match="not available"):
        Builder(Task("x", "NoSuchEnv-v0", 0.0, 1.0), workdir=tmp_path).build(["random"])


def test_random_data_is_seeded(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "a"))
    a = Builder("pointgoal", TINY_BUDGET, seed=3, workdir=tmp_path / "w").build(["random"])
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "b"))
    b = Builder("pointgoal", TINY_BUDGET, seed=3, workdir=tmp_path / "w").build(["random"])
    ea, eb = next(a["random"].iterate_episodes()), next(b["random"].iterate_episodes())
    assert np.array_equal(ea.actions, eb.actions)


def test_expert_and_medium_expert_with_a_larger_budget(built, tmp_path, monkeypatch):
    from dataclasses import replace
    _, _, _, root = built
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "store"))
    budget = replace(TINY_BUDGET, expert_train_steps=300, expert_steps=200)
    out = Builder("pointgoal", budget, seed=0, workdir=root / "work").build(
        ["medium", "expert", "medium-expert"])
    assert out["medium-expert"].total_steps == (out["medium"].total_steps
                                               + out["expert"].total_steps)
    assert "expert_evaluation_return" in out["expert"].storage.metadata["description"]


def test_a_build_refuses_ids_the_store_holds_before_training(built, monkeypatch):
    _, _, _, root = built  # the fixture's store holds pointgoal medium, medium-replay, random
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
    again = Builder("pointgoal", TINY_BUDGET, seed=0, workdir=root / "fresh-work")
    with pytest.raises(OPPOError, match="datasets 'oppo-sb/pointgoal/medium-v0', "
                                        "'oppo-sb/pointgoal/random-v0' already exist.*"
                                        "delete them with 'minari delete "
                                        "oppo-sb/pointgoal/medium-v0 "
                                        "oppo-sb/pointgoal/random-v0'"):
        again.build(["medium", "random"])
    assert not (root / "fresh-work").exists()  # nothing trained


def test_expert_data_needs_an_expert_budget(tmp_path):
    with pytest.raises(OPPOError, match="expert_train_steps > 0"):
        Builder("pointgoal", TINY_BUDGET, workdir=tmp_path).build(["expert"])


def test_batched_rollouts_are_seeded_and_complete():
    import gymnasium as gym

    from oppo_sb.envs.build import rollouts

    rng = np.random.default_rng(0)
    act = lambda obs: rng.uniform(-1, 1, (len(obs), 2))  # noqa: E731
    episodes = rollouts("oppo_sb/PointGoal-v0", act, seed=50, steps=300, n_envs=4)
    env = gym.make("oppo_sb/PointGoal-v0")
    starts = {tuple(env.reset(seed=50 + k)[0]) for k in range(len(episodes))}
    assert {tuple(e["observations"][0]) for e in episodes} == starts  # seeds 50, 51, ...
    lengths = [len(e["actions"]) for e in episodes]
    assert sum(lengths) >= 300 and sum(lengths[:-4]) < 300  # at most the 4 under way extra
    for e in episodes:
        assert len(e["observations"]) == len(e["actions"]) + 1 == len(e["rewards"]) + 1
    exact = rollouts("oppo_sb/PointGoal-v0", act, seed=7, episodes=3, n_envs=3)
    assert len(exact) == 3

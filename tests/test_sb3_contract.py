"""The stable-baselines3 model contract: predict, evaluate_policy, callbacks, logger."""

import csv

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from oppo_sb import OPPO, OPPOError, PreferenceSet
from tests.conftest import TINY


def _vec_env(n):
    return DummyVecEnv([lambda: Monitor(gym.make("oppo_sb/PointGoal-v0"))] * n)


def test_predict_single_and_batch(trained):
    action, state = trained.predict(np.zeros(2, np.float32))
    assert action.shape == (2,) and state[0].shape == (1, TINY.context_len, 2)
    actions, state = trained.predict(np.zeros((4, 2), np.float32))
    assert actions.shape == (4, 2) and state[3].tolist() == [1, 1, 1, 1]
    assert trained.action_space.contains(action.astype(np.float32))


def test_state_carries_history_and_episode_start_clears_it(trained):
    rng = np.random.default_rng(0)
    obs = [rng.uniform(-1, 1, (2, 2)).astype(np.float32) for _ in range(6)]
    state = None
    for o in obs[:5]:
        _, state = trained.predict(o, state=state)
    with_history, _ = trained.predict(obs[5], state=state)
    fresh, _ = trained.predict(obs[5][:1], episode_start=True)
    restarted, new_state = trained.predict(obs[5], state=state,
                                           episode_start=np.array([True, False]))
    assert np.allclose(restarted[0], fresh[0], atol=1e-6)
    assert np.allclose(restarted[1], with_history[1], atol=1e-6)
    assert not np.allclose(with_history[0], fresh[0])
    assert new_state[3].tolist() == [1, 6]
    assert state[3].tolist() == [5, 5]  # the caller's state is not modified


def test_evaluate_policy_matches_a_hand_written_loop(trained):
    venv = _vec_env(4)
    venv.seed(123)
    returns, _ = evaluate_policy(trained, venv, n_eval_episodes=8, return_episode_rewards=True)
    expected = []
    for i in range(4):
        env = gym.make("oppo_sb/PointGoal-v0")
        for episode in range(2):
            obs, _ = env.reset(seed=123 + i) if episode == 0 else env.reset()
            state, total, done = None, 0.0, False
            while not done:
                action, state = trained.predict(obs, state=state)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += reward
                done = terminated or truncated
            expected.append((i, episode, total))
    by_round = [r for _, _, r in sorted(expected, key=lambda e: (e[1], e[0]))]
    assert np.allclose(returns, by_round, rtol=1e-4)


def test_eval_and_checkpoint_callbacks_work_unmodified(model, dataset, prefs, tmp_path):
    eval_cb = EvalCallback(_vec_env(1), eval_freq=10, n_eval_episodes=2,
                           best_model_save_path=str(tmp_path / "best"),
                           log_path=str(tmp_path / "eval"), verbose=0)
    ckpt = CheckpointCallback(save_freq=10, save_path=str(tmp_path / "ckpt"))
    model.learn(dataset, prefs, total_steps=20, callback=[eval_cb, ckpt], log_interval=0)
    assert (tmp_path / "best" / "best_model.zip").exists()
    evaluations = np.load(tmp_path / "eval" / "evaluations.npz")
    assert evaluations["timesteps"].tolist() == [10, 20]
    assert OPPO.load(tmp_path / "ckpt" / "rl_model_10_steps.zip").num_timesteps == 10
    assert OPPO.load(tmp_path / "ckpt" / "rl_model_20_steps.zip").num_timesteps == 20


def test_a_callback_returning_false_stops_training(model, dataset, prefs):
    class StopAt(BaseCallback):
        def _on_step(self):
            return self.n_calls < 5

    model.learn(dataset, prefs, total_steps=50, callback=StopAt(), log_interval=0)
    assert model.num_timesteps == 5


def test_logger_records_losses_accuracy_and_learning_rates(model, dataset, prefs, tmp_path):
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(dataset, prefs, total_steps=10, log_interval=5)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("train/him_loss", "train/pm_loss", "train/norm_loss", "train/z_star_loss",
                "train/learning_rate", "train/z_star_learning_rate", "train/pref_accuracy",
                "eval/pref_accuracy_heldout", "time/iterations_per_second"):
        assert key in header
    assert len((tmp_path / "progress.csv").read_text().splitlines()) == 3


def test_logger_leaves_ties_out_of_the_preference_accuracies(model, dataset, prefs, tmp_path):
    """Ties order nothing: a batch or a held-out set of ties only logs no accuracy, not NaN."""
    y = np.full(len(prefs), 0.5)
    y[:2] = 1.0  # two decided training pairs; most batches of 4 hold ties only
    split = np.where(np.arange(len(prefs)) < len(prefs) // 2, "train", "val")
    ties = PreferenceSet({**prefs.pairs, "y": y, "split": split}, dict(prefs.metadata))
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(dataset, ties, total_steps=12, log_interval=1)
    rows = list(csv.DictReader((tmp_path / "progress.csv").open()))
    accuracy = [row["train/pref_accuracy"] for row in rows]
    assert "" in accuracy and all(a == "" or 0 <= float(a) <= 1 for a in accuracy)
    assert all(row.get("eval/pref_accuracy_heldout", "") == "" for row in rows)


def test_tensorboard_log(env, dataset, prefs, tmp_path):
    m = OPPO(env, config=TINY, seed=0, tensorboard_log=str(tmp_path))
    m.learn(dataset, prefs, total_steps=4, log_interval=2)
    assert list(tmp_path.glob("OPPO_1/events.out.tfevents.*"))


def test_progress_bar_counts_gradient_steps(model, dataset, prefs, capsys):
    model.learn(dataset, prefs, total_steps=7, log_interval=0, progress_bar=True)
    assert "7/7" in capsys.readouterr().out


def test_sb3_callbacks_that_count_env_steps_or_episodes(model, dataset, prefs, capsys):
    """SB3's ProgressBarCallback becomes OPPO's bar in gradient steps (its own counts env
    steps and failed on the missing count); StopTrainingOnMaxEpisodes is refused in one
    line; callbacks read locals["total_timesteps"] as the step count to reach, as in SB3."""
    from stable_baselines3.common.callbacks import ProgressBarCallback, StopTrainingOnMaxEpisodes

    class Reads(BaseCallback):
        def _on_training_start(self) -> None:
            self.target = self.locals["total_timesteps"]

        def _on_step(self) -> bool:
            return True

    reads = Reads()
    model.learn(dataset, prefs, total_steps=7, log_interval=0,
                callback=[ProgressBarCallback(), reads])
    assert "7/7" in capsys.readouterr().out and reads.target == 7
    model.learn(dataset, prefs, total_steps=3, log_interval=0, callback=reads,
                reset_num_timesteps=False)
    assert reads.target == 10
    with pytest.raises(OPPOError, match="StopTrainingOnMaxEpisodes counts env episodes"):
        model.learn(dataset, prefs, total_steps=3, callback=[StopTrainingOnMaxEpisodes(2)])
    assert model.num_timesteps == 10


def test_envs_that_normalise_observations_are_refused(model, dataset, prefs):
    """OPPO scales observations with its dataset's statistics: an env under VecNormalize or
    NormalizeObservation (as an online SB3 setup often has) would scale them twice, so it is
    refused in one line, as the env, through set_env and as EvalCallback's eval_env."""
    from stable_baselines3.common.vec_env import VecNormalize

    normalised = [VecNormalize(_vec_env(1), norm_reward=False),
                  gym.wrappers.NormalizeObservation(gym.make("oppo_sb/PointGoal-v0"))]
    for env in normalised:
        with pytest.raises(OPPOError, match="normalises observations"):
            OPPO(env, config=TINY)
        with pytest.raises(OPPOError, match="normalises observations"):
            model.set_env(env)
    with pytest.raises(OPPOError, match="EvalCallback's eval_env normalises observations"):
        model.learn(dataset, prefs, total_steps=2, callback=[EvalCallback(normalised[0])])
    assert model.num_timesteps == 0
    # rewards alone may be normalised: the observations reach the model as they are
    model.set_env(VecNormalize(_vec_env(1), norm_obs=False))
    assert model.get_env().num_envs == 1


def test_get_env_recovers_the_datasets_env(dataset, prefs):
    m = OPPO(gym.spaces.Box(-2, 2, (2,)), gym.spaces.Box(-1, 1, (2,)), config=TINY)
    assert m.get_env() is None
    m.learn(dataset, prefs, total_steps=1, log_interval=0)
    assert m.get_env().num_envs == 1 and m.get_vec_normalize_env() is None


def test_continue_with_reset_num_timesteps_false(model, dataset, prefs):
    model.learn(dataset, prefs, total_steps=5, log_interval=0)
    model.learn(dataset, prefs, total_steps=5, log_interval=0, reset_num_timesteps=False)
    assert model.num_timesteps == 10


def test_load_takes_sb3s_keywords(trained, tmp_path, capsys, monkeypatch):
    import zipfile

    path = trained.save(tmp_path / "m.zip")
    wider = gym.spaces.Box(-5.0, 5.0, (2,), np.float32)
    opened = []
    real_zip = zipfile.ZipFile
    monkeypatch.setattr(zipfile, "ZipFile", lambda *a, **k: opened.append(a) or real_zip(*a, **k))
    loaded = OPPO.load(path, custom_objects={"observation_space": wider, "lr_schedule": 0.0,
                                             "learning_rate": 0.0}, print_system_info=True,
                       force_reset=False)
    assert loaded.observation_space == wider and loaded.config == trained.config
    out = capsys.readouterr().out
    assert "== CURRENT SYSTEM INFO ==" in out and "== SAVED MODEL SYSTEM INFO ==" in out
    assert out.count("- PyTorch: ") == 2
    assert len(opened) == 1  # the file is read once, system info included
    monkeypatch.undo()
    with pytest.raises(OPPOError, match=r"custom_objects \(observation_space\) describes"):
        OPPO.load(path, custom_objects={"observation_space": gym.spaces.Box(-1, 1, (3,))})
    with pytest.raises(OPPOError, match=r"custom_objects \(config\).*OPPO.load\(path, "
                       r"field=value\)"):
        OPPO.load(path, custom_objects={"config": {"dropout": 0.0}})  # the rest: defaults
    assert OPPO.load(path, dropout=0.0).config.dropout == 0.0


def test_get_and_set_parameters_move_a_trained_model_into_another(trained, env, tmp_path):
    obs = np.array([[0.3, -0.2], [-0.5, 0.9]], np.float32)

    def acts(model: OPPO) -> np.ndarray:
        return model.predict(obs, state=None, episode_start=[True, True])[0]

    for given in (trained.get_parameters(), trained.save(tmp_path / "m.zip")):
        fresh = OPPO(env, config=TINY, seed=7)
        fresh.predict(obs)  # acting state built before the weights change
        assert not np.allclose(acts(fresh), acts(trained))
        fresh.set_parameters(given)
        np.testing.assert_array_equal(acts(fresh), acts(trained))
        np.testing.assert_array_equal(fresh.state_mean, trained.state_mean)
        moments = fresh.get_parameters()["optimizer"]["state"]
        assert moments and all(torch.equal(v["exp_avg"], trained.get_parameters()["optimizer"]
                                           ["state"][k]["exp_avg"]) for k, v in moments.items())
    partial = {k: v for k, v in trained.get_parameters().items() if k != "z_star.optimizer"}
    with pytest.raises(OPPOError, match=r"missing \['z_star.optimizer'\]"):
        OPPO(env, config=TINY).set_parameters(partial)
    OPPO(env, config=TINY).set_parameters(partial, exact_match=False)
    with pytest.raises(OPPOError, match="do not fit this model") as info:
        OPPO(env, config=TINY.replace(embed_dim=8)).set_parameters(trained.get_parameters())
    assert "\n" not in str(info.value)


def test_set_random_seed_restarts_training_from_the_seed_as_sb3s(trained, env, dataset, prefs,
                                                                 tmp_path):
    path = trained.save(tmp_path / "m.zip")

    def z_star_after(seed: int) -> torch.Tensor:
        model = OPPO.load(path, env=env)
        model.set_random_seed(seed)
        model.learn(dataset, prefs, total_steps=3, reset_num_timesteps=False, log_interval=0)
        return model.z_star.detach().clone()

    assert torch.equal(z_star_after(5), z_star_after(5))
    assert not torch.equal(z_star_after(5), z_star_after(6))
    model = OPPO.load(path)
    model.set_random_seed(5)
    assert model.seed == 5
    with pytest.raises(OPPOError, match="seed must be an integer"):
        model.set_random_seed(-1)


def test_an_env_id_is_made_and_a_policy_name_is_refused_as_an_sb3_user_writes_them(trained):
    model = OPPO("oppo_sb/PointGoal-v0", config=TINY)
    assert model.observation_space.shape == (2,) and model.get_env().num_envs == 1
    trained.set_env("oppo_sb/PointGoal-v0")
    with pytest.raises(OPPOError, match=r"OPPO takes no policy name \('MlpPolicy'.*give the "
                       r"env first, OPPO\(env\)"):
        OPPO("MlpPolicy", "oppo_sb/PointGoal-v0")
    with pytest.raises(OPPOError, match="environment 'Nope-v0' is not available"):
        OPPO("Nope-v0")


def test_total_timesteps_is_taken_as_sb3_spells_it(model, dataset, prefs):
    model.learn(dataset, prefs, total_timesteps=7, log_interval=0)
    assert model.num_timesteps == 7
    model.learn(dataset, prefs, total_steps=3, total_timesteps=3, log_interval=0)
    assert model.num_timesteps == 3
    with pytest.raises(OPPOError, match="total_steps=3 and total_timesteps=4 disagree"):
        model.learn(dataset, prefs, total_steps=3, total_timesteps=4)


def test_any_context_can_replace_z_star(trained):
    obs = np.zeros((3, 2), np.float32)
    base, _ = trained.predict(obs, episode_start=True)
    z = np.ones(TINY.z_dim, np.float32)
    with trained.using_context(z):
        other, _ = trained.predict(obs, episode_start=True)
    again, _ = trained.predict(obs, episode_start=True, context=z)
    assert np.allclose(other, again) and not np.allclose(base, other)
    assert np.allclose(trained.predict(obs, episode_start=True)[0], base)
    assert np.allclose(trained.context, trained.z_star.detach().numpy())


def test_encode_returns_one_context_per_segment(trained, dataset):
    batch = dataset.gather(np.arange(4), np.zeros(4, int), np.full(4, 15))
    z = trained.encode(batch)
    assert z.shape == (4, TINY.z_dim) and np.isfinite(z).all()


@pytest.mark.parametrize("obs", [np.zeros(3), np.zeros((2, 3)), np.zeros((1, 1, 2))])
def test_wrong_observation_shape_is_rejected(trained, obs):
    with pytest.raises(OPPOError, match="observation has shape"):
        trained.predict(obs)


def test_nan_observation_is_rejected(trained):
    with pytest.raises(OPPOError, match="NaN"):
        trained.predict(np.array([np.nan, 0.0]))


def test_state_for_another_batch_size_is_rejected(trained):
    _, state = trained.predict(np.zeros((2, 2)))
    with pytest.raises(OPPOError, match="state holds 2 envs"):
        trained.predict(np.zeros((3, 2)), state=state)

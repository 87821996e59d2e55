"""The plain ``action, _ = model.predict(obs)`` loop acts on the same history as the state path."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from oppo_sb import OPPOError
from tests.conftest import TINY


def _episodes(model, seed, episodes, mode):
    """Actions and returns of ``episodes`` PointGoal episodes. ``mode``: "state" passes the
    state back, "plain" discards it and calls ``model.reset()`` at each reset, "flag" discards
    it and passes ``episode_start=True`` on each first step, "one-step" forgets the history at
    every call (what a stateless predict did before it kept one)."""
    env = gym.make("oppo_sb/PointGoal-v0")
    actions, returns = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        if mode == "plain":
            model.reset()
        state, total, first, done = None, 0.0, True, False
        while not done:
            if mode == "state":
                action, state = model.predict(obs, state=state)
            elif mode == "one-step":
                model.reset()
                action, _ = model.predict(obs)
            else:
                action, _ = model.predict(obs, episode_start=first if mode == "flag" else None)
            first = False
            obs, reward, terminated, truncated, _ = env.step(action)
            actions.append(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return np.stack(actions), np.array(returns)


@pytest.mark.parametrize("mode", ["plain", "flag"])
def test_plain_loop_acts_as_the_state_path_across_resets(trained, mode):
    state_actions, state_returns = _episodes(trained, 7, 3, "state")
    plain_actions, plain_returns = _episodes(trained, 7, 3, mode)
    np.testing.assert_array_equal(plain_actions, state_actions)
    np.testing.assert_array_equal(plain_returns, state_returns)
    one_step_actions, _ = _episodes(trained, 7, 1, "one-step")
    assert not np.allclose(one_step_actions, state_actions[:len(one_step_actions)], atol=1e-3)


def test_vec_env_plain_loop_with_dones_matches_evaluate_policy(trained):
    venv = DummyVecEnv([lambda: Monitor(gym.make("oppo_sb/PointGoal-v0"))] * 2)
    venv.seed(11)
    expected, _ = evaluate_policy(trained, venv, n_eval_episodes=4, return_episode_rewards=True)
    venv.seed(11)
    obs, starts = venv.reset(), np.ones(2, bool)
    trained.reset()
    returns: list[float] = []
    while len(returns) < 4:
        action, _ = trained.predict(obs, episode_start=starts)
        obs, _, starts, infos = venv.step(action)
        returns += [info["episode"]["r"] for info in infos if "episode" in info]
    assert np.allclose(sorted(returns[:4]), sorted(expected), atol=1e-4)


def test_sb3s_own_loop_on_get_env_needs_no_episode_start(trained):
    """SB3's README loop on the model's env: obs = env.reset(); action, _ = model.predict(obs);
    obs, _, dones, _ = env.step(action), with no episode_start: the env the model hands out
    tells predict which of its envs it reset, as evaluate_policy's episode_start does."""
    trained.set_env(DummyVecEnv([lambda: Monitor(gym.make("oppo_sb/PointGoal-v0"))] * 2))
    env = trained.get_env()
    env.seed(11)
    expected, _ = evaluate_policy(trained, env, n_eval_episodes=4, return_episode_rewards=True)
    for _ in range(2):  # a second reset starts every history afresh again
        env.seed(11)
        obs, returns = env.reset(), []
        while len(returns) < 4:
            action, _ = trained.predict(obs)
            obs, _, _, infos = env.step(action)
            returns += [info["episode"]["r"] for info in infos if "episode" in info]
        assert np.allclose(sorted(returns[:4]), sorted(expected), atol=1e-4)
    # observations of another origin are not taken for the env's: no reset is read into them
    obs = env.reset()
    trained.predict(obs)
    _, state = trained.predict(obs.copy())
    assert (state[3] == 2).all()


def test_gymnasium_vector_env_with_same_step_autoreset_acts_as_one_env(trained):
    """README: gym.make_vec with SAME_STEP autoreset and episode_start = the last dones."""
    expected, _ = _episodes(trained, 3, 3, "state")
    venv = gym.make_vec("oppo_sb/PointGoal-v0", num_envs=2, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})
    obs, _ = venv.reset(seed=[3, 4])
    starts, actions = np.ones(2, bool), []
    trained.reset()
    while len(actions) < len(expected):  # env 0 plays the same 3 episodes as one env would
        action, _ = trained.predict(obs, episode_start=starts)
        actions.append(action[0])
        obs, _, terminated, truncated, _ = venv.step(action)
        starts = terminated | truncated
    np.testing.assert_allclose(np.stack(actions), expected, atol=1e-6)


def test_a_change_of_batch_size_starts_a_new_history(trained):
    obs = np.full((2, 2), 0.3, np.float32)
    for _ in range(3):
        trained.predict(obs)
    _, state = trained.predict(obs[:1])
    assert state[3].tolist() == [1]
    fresh, _ = trained.predict(obs, episode_start=True)
    _, state = trained.predict(obs)
    assert state[3].tolist() == [2, 2]
    assert not np.allclose(trained.predict(obs)[0], fresh)


def test_the_timestep_limit_starts_a_new_history(trained):
    obs = np.zeros(2, np.float32)
    trained.reset()
    first, _ = trained.predict(obs)
    for _ in range(TINY.max_timestep - 1):
        _, state = trained.predict(obs)
    assert state[3].tolist() == [TINY.max_timestep]
    after, state = trained.predict(obs)
    assert state[3].tolist() == [1]
    np.testing.assert_array_equal(after, first)


def test_explicit_state_loops_neither_see_nor_disturb_the_plain_history(trained):
    rng = np.random.default_rng(3)
    plain_obs = rng.uniform(-1, 1, (6, 2)).astype(np.float32)
    loop_obs = rng.uniform(-1, 1, (2, 4, 2)).astype(np.float32)

    def alone(obs):
        state, out = None, []
        for o in obs:
            action, state = trained.predict(o, state=state, episode_start=state is None)
            out.append(action)
        return np.stack(out)

    expected_plain = [trained.predict(o, episode_start=k == 0)[0] for k, o in enumerate(plain_obs)]
    expected_loops = [alone(obs) for obs in loop_obs]

    got_plain = [trained.predict(o, episode_start=k == 0)[0] for k, o in enumerate(plain_obs[:3])]
    states, got_loops = [None, None], [[], []]
    for t in range(4):  # two explicit loops at once, the first step of each a stateless call
        for k in range(2):
            action, states[k] = trained.predict(loop_obs[k, t], state=states[k],
                                                episode_start=states[k] is None)
            got_loops[k].append(action)
    got_plain += [trained.predict(o)[0] for o in plain_obs[3:]]
    np.testing.assert_array_equal(np.stack(got_plain), np.stack(expected_plain))
    for k in range(2):
        np.testing.assert_array_equal(np.stack(got_loops[k]), expected_loops[k])


def test_a_state_loop_begun_with_state_none_keeps_the_plain_history(trained):
    obs = np.random.default_rng(4).uniform(-1, 1, (5, 2)).astype(np.float32)
    trained.reset()
    expected = [trained.predict(o)[0] for o in obs]
    trained.reset()
    got = [trained.predict(o)[0] for o in obs[:3]]
    _, state = trained.predict(obs[0])  # a hand-written state loop's first step ...
    trained.predict(obs[1], state=state)  # ... whose state comes back: it was not ours
    got += [trained.predict(o)[0] for o in obs[3:]]
    np.testing.assert_array_equal(np.stack(got), np.stack(expected))


def test_episode_start_of_the_wrong_length_is_rejected(trained):
    with pytest.raises(OPPOError, match="episode_start has 3 entries for a batch of 2"):
        trained.predict(np.zeros((2, 2), np.float32), episode_start=np.ones(3, bool))
    for flags in ("yes", [np.nan, 1.0], [[1], [0, 1]]):
        with pytest.raises(OPPOError, match="episode_start must be flags"):
            trained.predict(np.zeros((2, 2), np.float32), episode_start=flags)
    # what SB3's loops pass: bools, or dones as floats
    trained.predict(np.zeros((2, 2), np.float32), episode_start=np.array([1.0, 0.0], np.float32))


def test_a_rejected_observation_leaves_the_plain_history_as_it_was(trained):
    obs = np.random.default_rng(6).uniform(-1, 1, (3, 2)).astype(np.float32)
    trained.reset()
    expected = [trained.predict(o)[0] for o in obs]
    trained.reset()
    got = [trained.predict(obs[0])[0]]
    with pytest.raises(OPPOError, match="NaN"):
        trained.predict(np.array([np.nan, 0.0], np.float32))
    got += [trained.predict(o)[0] for o in obs[1:]]
    np.testing.assert_array_equal(np.stack(got), np.stack(expected))

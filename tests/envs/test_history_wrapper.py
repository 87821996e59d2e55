import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from oppo_sb import OPPO, OPPOError
from oppo_sb.envs import HistoryWrapper
from tests.conftest import TINY


def _wrapped():
    return Monitor(HistoryWrapper(gym.make("oppo_sb/PointGoal-v0"), context_len=TINY.context_len))


@pytest.mark.filterwarnings("ignore:.*is different from the unwrapped")
def test_passes_the_gymnasium_env_checker():
    env = HistoryWrapper(gym.make("oppo_sb/PointGoal-v0"), context_len=4)
    check_env(env.unwrapped)
    check_env(env)
    remade = gym.make(env.spec)
    assert remade.observation_space["observation"].shape == (4, 2)


def test_observation_holds_the_last_k_steps():
    env = HistoryWrapper(gym.make("oppo_sb/PointGoal-v0"), context_len=3)
    obs, _ = env.reset(seed=0)
    assert obs["mask"].tolist() == [0, 0, 1] and obs["timestep"].tolist() == [0, 0, 0]
    first = obs["observation"][-1].copy()
    for k in range(4):
        obs, *_ = env.step(np.full(2, 0.1 * (k + 1), np.float32))
    assert obs["mask"].tolist() == [1, 1, 1] and obs["timestep"].tolist() == [2, 3, 4]
    assert np.allclose(obs["action"][:, 0], [0.3, 0.4, 0.0])
    obs, _ = env.reset(seed=0)
    assert np.allclose(obs["observation"][-1], first) and obs["mask"].sum() == 1


def test_wrapper_returns_equal_state_returns(trained):
    plain = DummyVecEnv([lambda: Monitor(gym.make("oppo_sb/PointGoal-v0"))] * 3)
    wrapped = DummyVecEnv([_wrapped] * 3)
    plain.seed(7)
    wrapped.seed(7)
    a, _ = evaluate_policy(trained, plain, n_eval_episodes=6, return_episode_rewards=True)
    b, _ = evaluate_policy(trained, wrapped, n_eval_episodes=6, return_episode_rewards=True)
    assert a == b


def test_model_builds_from_a_wrapped_env():
    model = OPPO(DummyVecEnv([_wrapped]), config=TINY)
    assert model.observation_space.shape == (2,)
    obs = model.get_env().reset()
    action, state = model.predict(obs)
    assert action.shape == (1, 2) and state is None


def test_wrong_context_length_is_rejected(trained):
    env = HistoryWrapper(gym.make("oppo_sb/PointGoal-v0"), context_len=TINY.context_len + 1)
    obs, _ = env.reset(seed=0)
    with pytest.raises(OPPOError, match="use context_len=5"):
        trained.predict(obs)


def test_works_in_gymnasium_sync_vector_env(trained):
    make = lambda: HistoryWrapper(gym.make("oppo_sb/PointGoal-v0"),  # noqa: E731
                                  context_len=TINY.context_len)
    sync = gym.vector.SyncVectorEnv([make, make])
    dummy = DummyVecEnv([make, make])
    obs_sync, _ = sync.reset(seed=[3, 4])
    dummy.seed(3)
    obs_dummy = dummy.reset()
    for _ in range(8):
        a_sync, _ = trained.predict(obs_sync)
        a_dummy, _ = trained.predict(obs_dummy)
        assert np.array_equal(a_sync, a_dummy)
        obs_sync, *_ = sync.step(a_sync)
        obs_dummy, *_ = dummy.step(a_dummy)


def test_the_dict_observation_is_the_context_buffer_s_own_form(trained):
    from oppo_sb.history import ContextBuffer

    env = HistoryWrapper(gym.make("oppo_sb/PointGoal-v0"), context_len=TINY.context_len)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(env.action_space.sample())
    buffer, single = ContextBuffer.from_observation(obs, TINY.context_len, 2, 2)
    assert single and buffer.lengths.tolist() == [2]
    for key, value in buffer.as_observation().items():
        np.testing.assert_array_equal(value, obs[key])
    gap = {**obs, "mask": np.array([0, 1, 0, 1, 1], np.int8)}
    with pytest.raises(OPPOError, match="has gaps"):
        trained.predict(gap)
    with pytest.raises(OPPOError, match="arrays of numbers"):
        trained.predict({**obs, "action": "left"})

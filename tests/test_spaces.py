"""Structured observations (Minari's mazes record Dict ones): flattened as gymnasium does,
trained on, saved, and predicted from as the env returns them."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv

from oppo_sb import OPPO, OPPOError, TrajectoryDataset
from oppo_sb.envs import HistoryWrapper, PointGoalEnv
from oppo_sb.reward import RewardModel
from oppo_sb.spaces import flat_box, flatten
from tests.conftest import TINY

NESTED = gym.spaces.Dict({
    "pose": gym.spaces.Box(-1.0, 1.0, (2, 3), np.float32),
    "phase": gym.spaces.Discrete(4, start=1),
    "goal": gym.spaces.Tuple((gym.spaces.Box(0.0, 5.0, (1,), np.float64),
                              gym.spaces.Discrete(2)))})


class SplitPoint(gym.ObservationWrapper):
    """PointGoal with its (x, y) observation as {"x": (1,), "y": (1,)}: flattened, the
    same vector, so a model must act exactly as one trained on the flat env."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = gym.spaces.Dict({
            "x": gym.spaces.Box(-2.0, 2.0, (1,), np.float32),
            "y": gym.spaces.Box(-2.0, 2.0, (1,), np.float32)})

    def observation(self, observation: np.ndarray) -> dict[str, np.ndarray]:
        return {"x": observation[:1].copy(), "y": observation[1:].copy()}


def test_flatten_lays_out_single_and_batched_observations_as_gymnasium_does():
    NESTED.seed(0)
    samples = [NESTED.sample() for _ in range(5)]
    expected = np.stack([gym.spaces.flatten(NESTED, s) for s in samples]).astype(np.float32)
    single, is_single = flatten(NESTED, samples[0])
    assert is_single and np.array_equal(single, expected[:1])
    batch = {"pose": np.stack([s["pose"] for s in samples]),
             "phase": np.array([s["phase"] for s in samples]),
             "goal": (np.stack([s["goal"][0] for s in samples]),
                      np.array([s["goal"][1] for s in samples]))}
    flat, is_single = flatten(NESTED, batch)
    assert not is_single and np.array_equal(flat, expected)
    box, reference = flat_box(NESTED), gym.spaces.flatten_space(NESTED)
    assert box.shape == reference.shape and box.dtype == np.float32
    assert np.array_equal(box.low, reference.low) and np.array_equal(box.high, reference.high)


@pytest.mark.parametrize(("observation", "message"), [
    ({"pose": np.zeros((2, 3)), "goal": (np.zeros(1), 0)}, r"lacks \['phase'\]"),
    ({"pose": np.zeros((3, 2)), "phase": 1, "goal": (np.zeros(1), 0)}, r"\['pose'\] has shape"),
    ({"pose": np.zeros((2, 3)), "phase": 5, "goal": (np.zeros(1), 0)}, r"integers in \[1, 5\)"),
    ({"pose": np.zeros((2, 2, 3)), "phase": 1, "goal": (np.zeros(1), 0)}, "batch size"),
    ({"pose": np.zeros((2, 3)), "phase": 1, "goal": (np.zeros(1),)}, r"lacks \['goal'\]\[1\]"),
    (np.zeros(10), r"lacks \['goal'\]"),
])
def test_a_wrong_structured_observation_is_one_line_naming_the_part(observation, message):
    model = OPPO(NESTED, gym.spaces.Box(-1, 1, (2,), np.float32), TINY, seed=0, device="cpu")
    with pytest.raises(OPPOError, match=message) as info:
        model.predict(observation)
    assert "\n" not in str(info.value)


def test_a_space_oppo_cannot_flatten_is_refused_naming_its_part():
    space = gym.spaces.Dict({"ok": gym.spaces.Box(-1, 1, (2,)), "text": gym.spaces.Text(5)})
    with pytest.raises(OPPOError, match=r"Text.*at \['text'\]"):
        OPPO(space, gym.spaces.Box(-1, 1, (2,), np.float32), TINY, device="cpu")


def split_dataset(dataset: TrajectoryDataset, space: gym.spaces.Space) -> TrajectoryDataset:
    episodes = [dataset.observations[a:b] for a, b in zip(dataset.offsets[:-1],
                                                          dataset.offsets[1:], strict=True)]
    actions = [dataset.actions[a:b] for a, b in zip(dataset.offsets[:-1], dataset.offsets[1:],
                                                    strict=True)]
    return TrajectoryDataset(episodes, actions, observation_space=space,
                             action_space=dataset.action_space)


def test_a_model_on_dict_observations_acts_as_the_flat_one_and_survives_save(
        dataset, prefs, tmp_path):
    dict_env = SplitPoint(PointGoalEnv())
    flat = OPPO(PointGoalEnv(), config=TINY, seed=0, device="cpu")
    split = OPPO(dict_env, config=TINY, seed=0, device="cpu")
    assert split.observation_space.shape == (2,)
    assert split.env_observation_space == dict_env.observation_space
    flat.learn(dataset, prefs, total_steps=20, log_interval=0)
    split.learn(split_dataset(dataset, dict_env.observation_space), prefs, total_steps=20,
                log_interval=0)
    loaded = OPPO.load(split.save(tmp_path / "split"), device="cpu")
    assert loaded.env_observation_space == dict_env.observation_space
    def score(model: OPPO, make) -> float:
        vec = DummyVecEnv([make] * 3)
        vec.seed(0)
        return evaluate_policy(model, vec, n_eval_episodes=3, warn=False)[0]

    for model in (split, loaded):
        assert score(model, lambda: SplitPoint(PointGoalEnv())) == pytest.approx(
            score(flat, PointGoalEnv), abs=1e-5)
    obs, _ = dict_env.reset(seed=3)
    flat_obs = np.concatenate([obs["x"], obs["y"]])
    np.testing.assert_allclose(loaded.predict(obs, state=None, episode_start=True)[0],
                               flat.predict(flat_obs, state=None, episode_start=True)[0],
                               atol=1e-6)
    loaded.set_env(SplitPoint(PointGoalEnv()))
    loaded.set_env(HistoryWrapper(SplitPoint(PointGoalEnv()), context_len=TINY.context_len))
    for model, other in ((loaded, PointGoalEnv()), (flat, SplitPoint(PointGoalEnv()))):
        with pytest.raises(OPPOError, match="differ from the model's"):
            model.set_env(other)
    history = HistoryWrapper(SplitPoint(PointGoalEnv()), context_len=TINY.context_len)
    wrapped, _ = history.reset(seed=3)
    np.testing.assert_array_equal(wrapped["observation"][-1], flat_obs)
    np.testing.assert_allclose(loaded.predict(wrapped)[0], flat.predict(
        flat_obs, state=None, episode_start=True)[0], atol=1e-6)


@pytest.mark.filterwarnings("ignore::UserWarning:minari")
def test_a_dict_minari_dataset_is_read_flat_and_keeps_its_space(minari_store):
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    rng = np.random.default_rng(0)
    space = gym.spaces.Dict({"achieved_goal": gym.spaces.Box(-5, 5, (2,), np.float64),
                             "observation": gym.spaces.Box(-5, 5, (4,), np.float64)})
    episodes = []
    for k, steps in enumerate((7, 5)):
        obs = {"achieved_goal": rng.normal(size=(steps + 1, 2)),
               "observation": rng.normal(size=(steps + 1, 4))}
        episodes.append(EpisodeBuffer(
            id=k, observations=obs, actions=rng.uniform(-1, 1, (steps, 2)).astype(np.float32),
            rewards=list(rng.normal(size=steps)), terminations=[False] * steps,
            truncations=[False] * (steps - 1) + [True]))
    minari.create_dataset_from_buffers(
        "test/maze/dict-v0", episodes, observation_space=space,
        action_space=gym.spaces.Box(-1, 1, (2,), np.float32), author="test",
        author_email="t@example.org", code_permalink="-", algorithm_name="random")
    data = TrajectoryDataset.from_minari("test/maze/dict-v0")
    assert data.observation_space == space and data.obs_dim == 6
    first = minari.load_dataset("test/maze/dict-v0")[0].observations
    np.testing.assert_allclose(data.observations[:7], np.concatenate(
        [first["achieved_goal"][:-1], first["observation"][:-1]], axis=1), rtol=1e-6)
    model = OPPO(data.observation_space, data.action_space, TINY, seed=0, device="cpu")
    assert model.predict({k: v[0] for k, v in first.items()})[0].shape == (2,)
    reward = RewardModel(6, 2, hidden=(8,), device="cpu")
    copy = reward.relabel("test/maze/dict-v0", "test/maze/dict-rpsi-v0", scale="none")
    assert copy.observation_space == space
    np.testing.assert_array_equal(copy[0].observations["observation"], first["observation"])
    np.testing.assert_allclose(copy[0].rewards, reward.predict(data.observations[:7],
                                                               data.actions[:7]), rtol=1e-5)

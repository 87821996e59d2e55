"""It learns: on PointGoal, where the preferred behaviour (go to the goal) is known."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

import oppo_sb.device
from oppo_sb import OPPO, OPPOConfig, scripted_preferences
from oppo_sb.envs import toy_dataset

CONFIG = OPPOConfig(context_len=10, batch_size=64, pref_batch_size=64, n_layer=1, embed_dim=32,
                    z_dim=16, warmup_steps=100, learning_rate=1e-3, dropout=0.0,
                    max_timestep=64, max_segment_len=20)
MARGINS: dict[str, tuple[float, float]] = {}


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_policy_under_z_star_beats_the_data_and_z_low(precision, monkeypatch):
    # bf16 arithmetic is the same with or without AMX (only slower without): test it anywhere.
    monkeypatch.setattr(oppo_sb.device, "_cpu_flags", lambda: frozenset({"amx_bf16"}))
    dataset = toy_dataset(150, seed=0)
    prefs = scripted_preferences(dataset, num_queries=500, segment_len=10, seed=0)
    env = DummyVecEnv([lambda: Monitor(gym.make("oppo_sb/PointGoal-v0"))] * 4)
    model = OPPO(env, config=CONFIG, seed=0, device="cpu", precision=precision)
    model.learn(dataset, prefs, total_steps=1000, log_interval=0)

    env.seed(0)
    z_star_return, _ = evaluate_policy(model, env, n_eval_episodes=20)
    _, worst = dataset.extreme_segments(CONFIG.context_len)
    with model.using_context(model.encode(worst)[0]):
        env.seed(0)
        z_low_return, _ = evaluate_policy(model, env, n_eval_episodes=20)
    data_mean = float(dataset.episode_returns().mean())
    # PointGoal returns are negative distances summed over 40 steps: the good behaviour policy
    # earns about -10, the dataset's mean is about -38 and the bad policy about -75.
    assert z_star_return > data_mean + 15, (z_star_return, data_mean)
    assert z_star_return > z_low_return + 30, (z_star_return, z_low_return)
    assert np.isfinite(z_low_return)
    MARGINS[precision] = (z_star_return - data_mean, z_star_return - z_low_return)
    if len(MARGINS) == 2:  # bf16 learns as well as fp32: margins within 20% of each other
        for fp32, bf16 in zip(MARGINS["fp32"], MARGINS["bf16"], strict=True):
            assert abs(bf16 - fp32) <= 0.2 * abs(fp32), MARGINS

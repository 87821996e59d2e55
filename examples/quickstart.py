"""Quick start: learn PointGoal from scripted preferences, then evaluate with SB3.

Run:  python examples/quickstart.py   (about a minute on 2 CPU cores)
"""

import gymnasium as gym
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from oppo_sb import OPPO, scripted_preferences
from oppo_sb.envs import toy_dataset

dataset = toy_dataset(150, seed=0)  # good, bad and random behaviour mixed
preferences = scripted_preferences(dataset, num_queries=500, segment_len=10, seed=0)
env = DummyVecEnv([lambda: Monitor(gym.make("oppo_sb/PointGoal-v0"))] * 4)

model = OPPO(env, seed=0, context_len=10, n_layer=1, embed_dim=32, learning_rate=1e-3,
             warmup_steps=100, dropout=0.0, max_timestep=64)
model.learn(dataset, preferences, total_steps=1000, progress_bar=True)
model.save("pointgoal_oppo.zip")

model = OPPO.load("pointgoal_oppo.zip")
mean, std = evaluate_policy(model, env, n_eval_episodes=20)
returns = dataset.episode_returns()
print(f"policy under z*: {mean:.1f} +- {std:.1f}   dataset: best {returns.max():.1f}, "
      f"mean {returns.mean():.1f}, worst {returns.min():.1f}")

# The loop an SB3 user writes first: the model keeps the last K steps itself; tell it where an
# episode starts with model.reset() (or predict(obs, episode_start=True)).
single = gym.make("oppo_sb/PointGoal-v0")
obs, _ = single.reset(seed=0)
model.reset()
total, done = 0.0, False
while not done:
    action, _ = model.predict(obs)
    obs, reward, terminated, truncated, _ = single.step(action)
    total += float(reward)
    done = terminated or truncated
print(f"one episode in a plain predict loop: {total:.1f}")

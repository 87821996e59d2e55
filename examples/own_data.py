"""Your own data: record a Minari dataset, write preference labels by hand, train OPPO inside
SB3's EvalCallback and CheckpointCallback.

Nothing here comes from oppo-sb's own builders: the dataset is written with Minari's API and
the labels as the `oppo-prefs` folder format (metadata.json + pairs.csv) a labelling tool
would write. Everything goes under ./own_data_example/ (the Minari store included), so your
~/.minari is left alone.

Run:  python examples/own_data.py   (about a minute on 2 CPU cores)
"""

import csv
import json
import os
import shutil

import gymnasium as gym
import minari
import numpy as np
from minari.data_collector import EpisodeBuffer
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from oppo_sb import OPPO

ROOT = os.path.abspath("own_data_example")
DATASET_ID = "example/pendulum/mixed-v0"
STEPS = int(os.environ.get("OWN_DATA_STEPS", 1500))  # gradient steps
shutil.rmtree(ROOT, ignore_errors=True)
os.environ["MINARI_DATASETS_PATH"] = os.path.join(ROOT, "minari")


def make_env() -> gym.Env:
    return gym.make("InvertedPendulum-v5", max_episode_steps=200)


# 1. Record episodes of controllers from useless to good (the gain) with Minari's own API.
env, rng, episodes = make_env(), np.random.default_rng(0), []
for episode in range(60):
    obs, _ = env.reset(seed=episode)
    gain = rng.uniform(0.0, 2.0)
    observations, actions, rewards, terminations, truncations = [obs], [], [], [], []
    done = False
    while not done:
        action = np.clip([gain * (10 * obs[1] + obs[3]) + rng.normal(0.0, 0.3)], -3, 3)
        action = action.astype(np.float32)
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(reward)
        terminations.append(terminated)
        truncations.append(truncated)
        done = terminated or truncated
    episodes.append(EpisodeBuffer(id=episode, observations=observations, actions=actions,
                                  rewards=rewards, terminations=terminations,
                                  truncations=truncations))  # T+1 observations, T actions
dataset = minari.create_dataset_from_buffers(
    DATASET_ID, episodes, env=env, eval_env=env.spec, algorithm_name="noisy linear controller",
    author="you", author_email="you@example.org", code_permalink="examples/own_data.py",
    description="InvertedPendulum, 60 episodes of controllers from useless to good",
    ref_min_score=0.0, ref_max_score=200.0)
lengths = {ep.id: len(ep.actions) for ep in dataset.iterate_episodes()}
returns = np.array([ep.rewards.sum() for ep in dataset.iterate_episodes()])

# 2. Label segment pairs by hand (here a stand-in annotator: a 10-step segment from an
#    episode that kept the pole up longer is preferred). y = P(segment j preferred).
prefs_dir = os.path.join(ROOT, "prefs")
os.makedirs(prefs_dir)
with open(os.path.join(prefs_dir, "pairs.csv"), "w", newline="") as f:
    writer = csv.writer(f)
    writer.writerow(["episode_id_i", "start_i", "episode_id_j", "start_j", "length", "y"])
    long_enough = [i for i, n in lengths.items() if n >= 10]
    for _ in range(400):
        i, j = rng.choice(long_enough, size=2)
        y = 0.5 if lengths[i] == lengths[j] else float(lengths[j] > lengths[i])
        writer.writerow([i, rng.integers(lengths[i] - 9), j, rng.integers(lengths[j] - 9), 10, y])
with open(os.path.join(prefs_dir, "metadata.json"), "w") as f:
    json.dump({"format": "oppo-prefs", "version": 1, "dataset_id": DATASET_ID,
               "dataset_total_episodes": dataset.total_episodes,
               "dataset_total_steps": dataset.total_steps, "source": "human",
               "teacher": {"rule": "longer episode preferred"}}, f)

# 3. Train with SB3's callbacks: evaluations in gradient steps, checkpoints as model files.
model = OPPO(dataset.observation_space, dataset.action_space, seed=0, context_len=10,
             n_layer=1, embed_dim=32, learning_rate=1e-3, warmup_steps=100, max_timestep=200)
eval_env = make_vec_env(make_env, n_envs=2, seed=0)
callbacks = [EvalCallback(eval_env, eval_freq=max(STEPS // 3, 1), n_eval_episodes=4,
                          log_path=os.path.join(ROOT, "eval"), verbose=0),
             CheckpointCallback(save_freq=max(STEPS // 3, 1), save_path=os.path.join(ROOT, "ckpt"))]
model.learn(f"minari:{DATASET_ID}", prefs_dir, total_steps=STEPS, callback=callbacks)
model.save(os.path.join(ROOT, "pendulum_oppo.zip"))

model = OPPO.load(os.path.join(ROOT, "pendulum_oppo.zip"))
mean, std = evaluate_policy(model, eval_env, n_eval_episodes=10)
print(f"policy under z*: {mean:.1f} +- {std:.1f}   dataset: best {returns.max():.1f}, "
      f"mean {returns.mean():.1f}, worst {returns.min():.1f}")
print(f"checkpoints: {sorted(os.listdir(os.path.join(ROOT, 'ckpt')))}")

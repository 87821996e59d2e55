"""The plain ``action, _ = model.predict(obs)`` loop against the state path, on a real task.

    python benchmarks/plain_loop.py --dataset hopper-medium-replay --steps 4000

Trains OPPO (the benchmarks' ``cpu`` preset, 1000 scripted labels) on a locally built dataset,
or loads ``--model``, then plays the same seeded episodes three ways: the plain loop with
``model.reset()`` at each ``env.reset()``, the loop that passes ``state`` back (as
``evaluate_policy`` does), and a one-step history (``model.reset()`` before every call, what a
stateless ``predict`` did before the model kept its own history). Then, on one env in a
VecEnv (seeded once, as SB3 seeds one), SB3's own loop on ``model.get_env()`` (``obs =
env.reset()``, ``action, _ = model.predict(obs)``, ``env.step(action)``, no ``episode_start``)
against ``evaluate_policy`` on the same env and seed, and the same loop fed copies of the
observations, so that predict cannot tell they came from the env that reset (what that loop
did before the env said which envs it reset). Prints return and length per way.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from oppo_sb import OPPO, OPPOConfig, scripted_preferences
from oppo_sb.minari_io import as_trajectory_dataset


def play(model: OPPO, env_id: str, episodes: int, seed: int, way: str
         ) -> tuple[np.ndarray, np.ndarray]:
    env = gym.make(env_id)
    returns, lengths = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        model.reset()
        state, total, steps, done = None, 0.0, 0, False
        while not done:
            if way == "state":
                action, state = model.predict(obs, state=state)
            else:
                if way == "one-step":
                    model.reset()
                action, _ = model.predict(obs)
            obs, reward, terminated, truncated, _ = env.step(action)
            total, steps = total + float(reward), steps + 1
            done = terminated or truncated
        returns.append(total)
        lengths.append(steps)
    return np.array(returns), np.array(lengths)


def play_vec(model: OPPO, env_id: str, episodes: int, seed: int, way: str
             ) -> tuple[np.ndarray, np.ndarray]:
    model.set_env(DummyVecEnv([lambda: Monitor(gym.make(env_id))]))
    env = model.get_env()
    assert env is not None
    env.seed(seed)
    if way == "evaluate_policy":
        returns, lengths = evaluate_policy(model, env, n_eval_episodes=episodes,
                                           return_episode_rewards=True)
        return np.array(returns), np.array(lengths)
    model.reset()  # both loops start afresh: they differ in the episodes after the first
    obs = env.reset()
    finished: list[dict[str, float]] = []
    while len(finished) < episodes:
        action, _ = model.predict(np.array(obs) if way == "sb3-loop-unseen" else obs)
        obs, _, _, infos = env.step(action)
        finished += [info["episode"] for info in infos if "episode" in info]
    return np.array([e["r"] for e in finished]), np.array([e["l"] for e in finished])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="hopper-medium-replay")
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--model", help="a model file to use instead of training one")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    data = as_trajectory_dataset(f"minari:{args.dataset}")
    if args.model:
        model = OPPO.load(args.model, device="cpu")
    else:
        started = time.perf_counter()
        config = OPPOConfig(embed_dim=64, n_layer=2, warmup_steps=max(args.steps // 10, 1))
        model = OPPO(data.observation_space, data.action_space, config, seed=args.seed,
                     device="cpu")
        model.learn(data, scripted_preferences(data, 1000, 20, seed=args.seed), args.steps,
                    log_interval=0)
        print(f"trained {args.steps} steps in {time.perf_counter() - started:.0f} s")
    env_id = data.env_spec.id
    for way in ("plain", "state", "one-step", "evaluate_policy", "sb3-loop", "sb3-loop-unseen"):
        player = play if way in ("plain", "state", "one-step") else play_vec
        returns, lengths = player(model, env_id, args.episodes, 1000, way)
        print(f"{way:<15} return {returns.mean():8.1f} +- {returns.std():6.1f}   "
              f"length {lengths.mean():6.1f}   returns {np.round(returns, 1).tolist()}")


if __name__ == "__main__":
    main()

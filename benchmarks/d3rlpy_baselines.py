"""Train and evaluate one d3rlpy baseline on a Minari dataset; print one JSON line.

Runs inside the d3rlpy environment (.venv-d3rlpy, made by benchmarks/minari_consumers.sh),
which pins its own gymnasium; benchmarks/harness.py calls it. Hyperparameters follow
d3rlpy's MuJoCo reproduction settings; DT takes the network sizes it is given so that it
matches OPPO's policy.

    .venv-d3rlpy/bin/python benchmarks/d3rlpy_baselines.py iql oppo-sb/hopper/medium-v0 \
        --seed 0 --steps 5000 --episodes 10

With ``--checkpoint FILE --checkpoint-every N`` the training state (networks, optimisers,
learning-rate schedules, d3rlpy's step counter and the numpy, torch and Python random
streams) is saved every N steps, and a rerun resumes from the last save: the same result as
one uninterrupted run (d3rlpy draws its batches from numpy's global stream).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np


def build(algo: str, args: argparse.Namespace) -> Any:
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory
    from d3rlpy.optimizers import AdamWFactory, CosineAnnealingLRFactory
    from d3rlpy.preprocessing import (
        MultiplyRewardScaler,
        ReturnBasedRewardScaler,
        StandardObservationScaler,
    )

    obs = StandardObservationScaler()
    if algo == "iql":
        return d3rlpy.algos.IQLConfig(
            actor_learning_rate=3e-4, critic_learning_rate=3e-4, batch_size=256,
            weight_temp=3.0, max_weight=100.0, expectile=0.7, observation_scaler=obs,
            reward_scaler=ReturnBasedRewardScaler(multiplier=1000.0),
            actor_optim_factory=d3rlpy.optimizers.AdamFactory(
                lr_scheduler_factory=CosineAnnealingLRFactory(T_max=args.steps)),
        ).create(device=args.device)
    if algo == "bc":
        return d3rlpy.algos.BCConfig(batch_size=100, learning_rate=1e-3,
                                     observation_scaler=obs).create(device=args.device)
    if algo == "dt":
        return d3rlpy.algos.DecisionTransformerConfig(
            batch_size=64, learning_rate=1e-4, context_size=args.context_len,
            num_heads=1, num_layers=args.n_layer, max_timestep=1000,
            encoder_factory=VectorEncoderFactory([args.embed_dim], exclude_last_activation=True),
            optim_factory=AdamWFactory(weight_decay=1e-4, clip_grad_norm=0.25),
            observation_scaler=obs, reward_scaler=MultiplyRewardScaler(0.001),
            position_encoding_type=d3rlpy.PositionEncodingType.GLOBAL,
        ).create(device=args.device)
    raise SystemExit(f"unknown algorithm {algo!r}")


def rollout_returns(policy: Any, env: Any, episodes: int, seed: int, stateful: bool
                    ) -> list[float]:
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        if stateful:
            policy.reset()
        reward, total, done = 0.0, 0.0, False
        while not done:
            if stateful:
                action = policy.predict(obs, reward)
            else:
                action = policy.predict(np.asarray(obs, np.float32)[None])[0]
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


def load(dataset_id: str, make_env: bool = True) -> tuple[Any, Any]:
    """d3rlpy's MDPDataset and (with ``make_env``) a fresh env for a Minari dataset.

    Not d3rlpy.datasets.get_minari: in d3rlpy 2.8.1 it concatenates each episode's T+1
    observations with its T actions, so from the second episode on every observation is
    paired with another step's action. Here the final observation of each episode is dropped.
    """
    import d3rlpy
    import gymnasium as gym
    import minari

    source = minari.load_dataset(dataset_id)
    episodes = list(source.iterate_episodes())
    dataset = d3rlpy.dataset.MDPDataset(
        observations=np.concatenate([e.observations[:-1] for e in episodes]),
        actions=np.concatenate([e.actions for e in episodes]),
        rewards=np.concatenate([e.rewards for e in episodes]),
        terminals=np.concatenate([e.terminations for e in episodes]),
        timeouts=np.concatenate([e.truncations for e in episodes]))
    return dataset, gym.make(source.spec.env_spec.id) if make_env else None


def _random_state() -> dict[str, Any]:
    import torch

    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, state, gauss_next = random.getstate()
    return {"numpy": [kind, np.asarray(keys).tolist(), pos, has_gauss, gauss],
            "torch": torch.get_rng_state().tolist(),
            "python": [version, list(state), gauss_next]}


def _set_random_state(saved: dict[str, Any]) -> None:
    import torch

    kind, keys, pos, has_gauss, gauss = saved["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
    torch.set_rng_state(torch.tensor(saved["torch"], dtype=torch.uint8))
    version, state, gauss_next = saved["python"]
    random.setstate((version, tuple(state), gauss_next))


def train(algo: Any, dataset: Any, steps: int, checkpoint: Path | None,
          every: int) -> tuple[float, float]:
    """Fit ``steps`` gradient steps in chunks of ``every``, saving after each chunk to
    ``checkpoint`` (its ``.json`` names the current weights file, written last, so a run
    killed mid-save resumes from the previous one). Returns the training wall time summed
    over sittings, and the part of it from earlier sittings (0 for a fresh run)."""
    import d3rlpy

    meta_file = checkpoint.with_suffix(".json") if checkpoint else None
    done, wall = 0, 0.0
    if meta_file is not None and meta_file.exists():
        meta = json.loads(meta_file.read_text())
        if meta["steps"] != steps:
            raise SystemExit(f"{checkpoint} belongs to a {meta['steps']}-step run; delete "
                             f"{meta_file.name} to start this one again")
        algo.build_with_dataset(dataset)
        algo.load_model(str(meta_file.with_name(meta["weights"])))
        algo.set_grad_step(meta["step"])
        _set_random_state(meta["random"])
        done, wall = meta["step"], meta["wall_s"]
    earlier = wall
    chunk = every if every > 0 else steps
    while done < steps:
        n = min(chunk, steps - done)
        started = time.perf_counter()
        algo.fit(dataset, n_steps=n, n_steps_per_epoch=n, show_progress=False,
                 logger_adapter=d3rlpy.logging.NoopAdapterFactory(), save_interval=10**9)
        wall += time.perf_counter() - started
        done += n
        if meta_file is not None:
            weights = meta_file.with_name(f"{meta_file.stem}-{done}.pt")
            algo.save_model(str(weights))
            meta = {"steps": steps, "step": done, "wall_s": wall, "weights": weights.name,
                    "random": _random_state()}
            tmp = meta_file.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(meta))
            previous = (json.loads(meta_file.read_text())["weights"]
                        if meta_file.exists() else None)
            os.replace(tmp, meta_file)
            if previous and previous != weights.name:
                meta_file.with_name(previous).unlink(missing_ok=True)
    return wall, earlier


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("algo", choices=("iql", "bc", "dt"))
    parser.add_argument("dataset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--episodes", type=int, default=10,
                        help="evaluation episodes here; 0 skips evaluation (no env is made)")
    parser.add_argument("--save-policy", default=None,
                        help="write the greedy policy as TorchScript (.pt), for evaluation "
                             "where d3rlpy's environment cannot make the env; not for DT")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="save the training state here (a .json beside its weights); "
                             "a rerun resumes from it")
    parser.add_argument("--checkpoint-every", type=int, default=0,
                        help="steps between saves (0: once, at the end)")
    parser.add_argument("--eval-seed", type=int, default=1000)
    parser.add_argument("--device", default="cpu:0", help="d3rlpy's device: cpu:0 or cuda:0")
    parser.add_argument("--context-len", type=int, default=20)
    parser.add_argument("--n-layer", type=int, default=3)
    parser.add_argument("--embed-dim", type=int, default=128)
    parser.add_argument("--target-return", type=float, default=None,
                        help="DT's return-to-go at the start (default: the dataset's best "
                             "episode return)")
    args = parser.parse_args()

    warnings.filterwarnings("ignore")
    import d3rlpy

    d3rlpy.seed(args.seed)
    if args.save_policy and args.algo == "dt":
        raise SystemExit("--save-policy: DT acts through a stateful wrapper; not exported")
    dataset, env = load(args.dataset, make_env=args.episodes > 0)
    algo = build(args.algo, args)
    if args.checkpoint is not None:
        args.checkpoint.parent.mkdir(parents=True, exist_ok=True)
    wall, earlier = train(algo, dataset, args.steps, args.checkpoint, args.checkpoint_every)
    if args.save_policy:
        algo.save_policy(args.save_policy)
    target, returns = None, []
    if args.episodes and args.algo == "dt":
        target = args.target_return
        if target is None:
            target = max(float(np.sum(e.rewards)) for e in dataset.episodes)
        returns = rollout_returns(algo.as_stateful_wrapper(target_return=target), env,
                                  args.episodes, args.eval_seed, stateful=True)
    elif args.episodes:
        returns = rollout_returns(algo, env, args.episodes, args.eval_seed, stateful=False)
    print(json.dumps({"returns": returns, "train_wall_s": wall, "earlier_train_wall_s": earlier,
                      "target_return": target,
                      "d3rlpy": d3rlpy.__version__}))


if __name__ == "__main__":
    main()

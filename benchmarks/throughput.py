"""Training and acting speed at the paper's sizes, against a plain fp32 eager baseline.

    python benchmarks/throughput.py            # about 3 minutes on 2 CPU cores

Everything runs in one process on the same machine (memory in child processes, so each
peak RSS is its own). Shapes are Hopper's (11-D observations, 3-D actions), K = 20,
batch 64 windows + 64 preference pairs of 20 steps, 3 layers, width 128 (OPPOConfig()).

The baseline is the same model with PyTorch's own dropout and a full policy forward at
acting time; the optimised path is what oppo-sb runs: 16-bit-mask dropout and a policy whose
last block computes only the newest state token when acting.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from oppo_sb import OPPO, OPPOConfig, TrajectoryDataset, scripted_preferences
from oppo_sb import nets as nets_module

OBS_DIM, ACT_DIM = 11, 3


@contextmanager
def baseline_mode(model: OPPO) -> Iterator[None]:
    """PyTorch's F.dropout and a full policy forward when acting."""
    fast_dropout, policy_forward = nets_module.dropout, model.policy.forward

    def full_forward(*args: object, last_only: bool = False) -> torch.Tensor:
        return policy_forward(*args)[:, -1:]  # type: ignore[arg-type]

    nets_module.dropout = lambda x, p, training: F.dropout(x, p, training)  # type: ignore
    model.policy.forward = full_forward  # type: ignore[method-assign]
    try:
        yield
    finally:
        nets_module.dropout = fast_dropout
        model.policy.forward = policy_forward  # type: ignore[method-assign]


def synthetic_dataset(episodes: int, length: int, seed: int = 0) -> TrajectoryDataset:
    rng = np.random.default_rng(seed)
    return TrajectoryDataset(
        [rng.normal(size=(length, OBS_DIM)).astype(np.float32) for _ in range(episodes)],
        [rng.uniform(-1, 1, size=(length, ACT_DIM)).astype(np.float32) for _ in range(episodes)],
        [rng.normal(size=length).astype(np.float32) for _ in range(episodes)],
        action_space=gym.spaces.Box(-1, 1, (ACT_DIM,), np.float32))


def new_model(config: OPPOConfig) -> OPPO:
    return OPPO(gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32),
                gym.spaces.Box(-1, 1, (ACT_DIM,), np.float32), config, seed=0, device="cpu")


def matmul_peak(dtype: torch.dtype = torch.float32, n: int = 2048, reps: int = 10) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(2):
        a @ b
    start = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - start)


def seconds_per_call(fn: Callable[[], object], reps: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    start = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - start) / reps


def cpu_has_fast_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def acting_latency(model: OPPO, n_envs: int, reps: int) -> float:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n_envs, OBS_DIM)).astype(np.float32)
    state = None
    for _ in range(model.config.context_len):  # a full window, as mid-episode
        _, state = model.predict(obs, state)
    full_state = state

    def act() -> None:
        model.predict(obs, full_state)

    return seconds_per_call(act, reps, warmup=10)


def child_memory(baseline: bool, steps: int) -> None:
    """Peak RSS while training on a 1M-step dataset (run in a fresh process)."""
    dataset = synthetic_dataset(1000, 1000)
    prefs = scripted_preferences(dataset, 1000, 20, seed=0)
    model = new_model(OPPOConfig())
    if baseline:
        with baseline_mode(model):
            model.learn(dataset, prefs, steps, log_interval=0)
    else:
        model.learn(dataset, prefs, steps, log_interval=0)
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"peak_rss_mib": peak_mib, "steps": dataset.num_steps}))


def memory_in_child(baseline: bool, steps: int) -> dict[str, float]:
    args = [sys.executable, __file__, "--child-memory", "--steps", str(steps)]
    if baseline:
        args.append("--baseline")
    out = subprocess.run(args, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-steps", type=int, default=10)
    parser.add_argument("--memory-steps", type=int, default=5)
    parser.add_argument("--child-memory", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--baseline", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--steps", type=int, default=5, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child_memory:
        child_memory(args.baseline, args.steps)
        return

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    peak = matmul_peak()
    print(f"matmul peak (fp32, 2048^3): {peak / 1e9:.1f} GFLOP/s")
    if cpu_has_fast_bf16():
        print(f"bf16 matmul: {matmul_peak(torch.bfloat16) / 1e9:.1f} GFLOP/s")
    else:
        bf16 = matmul_peak(torch.bfloat16, n=512, reps=2)
        print(f"bf16 autocast: not used (no AMX / AVX512-BF16 on this CPU; bf16 matmul runs "
              f"at {bf16 / 1e9:.1f} GFLOP/s here)")

    config = OPPOConfig()
    dataset = synthetic_dataset(100, 1000)
    prefs = scripted_preferences(dataset, 1000, config.context_len, seed=0)
    model = new_model(config)
    with FlopCounterMode(display=False) as counter:
        model.train_step(dataset, prefs)
    flops = counter.get_total_flops()

    def step() -> None:
        model.train_step(dataset, prefs)

    fast = seconds_per_call(step, args.train_steps)
    with baseline_mode(model):
        base = seconds_per_call(step, args.train_steps)
    print(f"\ntraining step: {flops / 1e9:.1f} GFLOP (forward + backward, counted)")
    rows = [("training it/s", 1 / fast, 1 / base, "higher")]
    print(f"  fraction of matmul peak: oppo-sb {flops / fast / peak:.0%}, "
          f"baseline {flops / base / peak:.0%}")

    for n_envs, reps in ((1, 300), (16, 100)):
        fast_act = acting_latency(model, n_envs, reps)
        with baseline_mode(model):
            base_act = acting_latency(model, n_envs, reps)
        rows.append((f"predict ms (batch {n_envs})", fast_act * 1e3, base_act * 1e3, "lower"))

    fast_mem = memory_in_child(False, args.memory_steps)
    base_mem = memory_in_child(True, args.memory_steps)
    rows.append((f"peak RSS MiB ({fast_mem['steps'] / 1e6:.0f}M-step dataset)",
                 fast_mem["peak_rss_mib"], base_mem["peak_rss_mib"], "lower"))

    print(f"\n{'figure':<36}{'oppo-sb':>10}{'baseline':>10}{'ratio':>8}")
    for name, ours, theirs, better in rows:
        ratio = ours / theirs if better == "higher" else theirs / ours
        print(f"{name:<36}{ours:>10.2f}{theirs:>10.2f}{ratio:>7.2f}x")
    print("(ratio > 1 means oppo-sb is better)")


if __name__ == "__main__":
    main()

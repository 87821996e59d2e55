"""Training and acting speed at the paper's sizes, against a plain eager baseline.

    python benchmarks/throughput.py                 # about 4 minutes on 2 CPU cores
    python benchmarks/throughput.py --device cuda   # the same on a GPU (benchmarks/gpu_check.sh)
    python benchmarks/throughput.py --preset cpu    # the benchmarks' small model
    python benchmarks/throughput.py --compiled-acting --rounds 0   # predict, compile=True
    python benchmarks/throughput.py --preset cpu --quality-steps 300 --rounds 0 \
        --emulated-bf16                             # HIM loss after 300 steps, fp32 vs bf16

Everything runs in one process on the same machine, optimised and baseline in alternating
rounds (median of the rounds), memory in child processes so each peak RSS is its own.
Shapes are Hopper's (11-D observations, 3-D actions), K = 20, batch 64 windows + 64
preference pairs of 20 steps; ``paper`` is OPPOConfig() (3 layers, width 128).

The baseline is the same model as a new user of plain PyTorch would write it: ``F.dropout``,
the for-loop AdamW, ``Module.train()`` / ``eval()`` on every call and a full policy forward
when acting. The optimised path is what oppo-sb runs, in each precision this machine has
(fp32 always; bf16 where the hardware has bf16 arithmetic) and in the one "auto" picks.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from oppo_sb import OPPO, OPPOConfig, PreferenceSet, TrajectoryDataset, scripted_preferences
from oppo_sb import nets as nets_module
from oppo_sb import oppo as oppo_module
from oppo_sb.device import (
    acting_precision,
    cpu_description,
    native_bf16,
    resolve_device,
    resolve_precision,
)

OBS_DIM, ACT_DIM = 11, 3
PRESETS: dict[str, dict[str, Any]] = {"paper": {}, "cpu": {"embed_dim": 64, "n_layer": 2}}


@contextmanager
def baseline_mode(model: OPPO) -> Iterator[None]:
    """PyTorch's F.dropout, for-loop AdamW, train()/eval() per call, a full acting forward."""
    fast_dropout, policy_forward = nets_module.dropout, model.policy.forward
    set_training, optimizer = oppo_module._set_training, model.optimizer

    def full_forward(*args: object) -> torch.Tensor:
        return policy_forward(*args)[:, -1]  # type: ignore[arg-type]

    def plain_set_training(module: torch.nn.Module, training: bool) -> None:
        module.train(training)

    plain = torch.optim.AdamW(optimizer.param_groups[0]["params"],
                              lr=optimizer.param_groups[0]["lr"],
                              weight_decay=optimizer.param_groups[0]["weight_decay"])
    nets_module.dropout = lambda x, p, training: F.dropout(x, p, training)
    oppo_module._set_training = plain_set_training
    model.policy.act = full_forward  # type: ignore[method-assign, assignment]
    model.optimizer = plain
    try:
        yield
    finally:
        nets_module.dropout = fast_dropout
        oppo_module._set_training = set_training
        del model.policy.act  # the class's method again
        model.optimizer = optimizer


def synthetic_dataset(episodes: int, length: int, seed: int = 0) -> TrajectoryDataset:
    rng = np.random.default_rng(seed)
    return TrajectoryDataset(
        [rng.normal(size=(length, OBS_DIM)).astype(np.float32) for _ in range(episodes)],
        [rng.uniform(-1, 1, size=(length, ACT_DIM)).astype(np.float32) for _ in range(episodes)],
        [rng.normal(size=length).astype(np.float32) for _ in range(episodes)],
        action_space=gym.spaces.Box(-1, 1, (ACT_DIM,), np.float32))


def new_model(config: OPPOConfig, device: str = "cpu", precision: str = "fp32") -> OPPO:
    return OPPO(gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32),
                gym.spaces.Box(-1, 1, (ACT_DIM,), np.float32), config, seed=0, device=device,
                precision=precision)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def matmul_peak(device: torch.device, dtype: torch.dtype, n: int = 2048, reps: int = 10
                ) -> float:
    """FLOP/s of an n^3 matrix product (n = 2048 on a CPU, 8192 on a GPU)."""
    a = torch.randn(n, n, dtype=dtype, device=device)
    b = torch.randn(n, n, dtype=dtype, device=device)
    for _ in range(2):
        a @ b
    synchronize(device)
    start = time.perf_counter()
    for _ in range(reps):
        a @ b
    synchronize(device)
    return 2 * n**3 * reps / (time.perf_counter() - start)


def seconds_per_call(fn: Callable[[], object], reps: int, device: torch.device,
                     warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    synchronize(device)
    start = time.perf_counter()
    for _ in range(reps):
        fn()
    synchronize(device)
    return (time.perf_counter() - start) / reps


def alternating(fast: Callable[[], float], base: Callable[[], float], rounds: int
                ) -> tuple[float, float]:
    """Medians of ``rounds`` alternating measurements (noise on a shared machine)."""
    a, b = [], []
    for _ in range(rounds):
        a.append(fast())
        b.append(base())
    return statistics.median(a), statistics.median(b)


def acting_latency(model: OPPO, n_envs: int, reps: int) -> float:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n_envs, OBS_DIM)).astype(np.float32)
    state = None
    for _ in range(model.config.context_len):  # a full window, as mid-episode
        _, state = model.predict(obs, state)
    full_state = state

    def act() -> None:
        model.predict(obs, full_state)

    return seconds_per_call(act, reps, model.device, warmup=10)


def child_memory(baseline: bool, steps: int, preset: str) -> None:
    """Peak RSS while training on a 1M-step dataset (run in a fresh process)."""
    dataset = synthetic_dataset(1000, 1000)
    prefs = scripted_preferences(dataset, 1000, 20, seed=0)
    model = new_model(OPPOConfig(**PRESETS[preset]))
    if baseline:
        with baseline_mode(model):
            model.learn(dataset, prefs, steps, log_interval=0)
    else:
        model.learn(dataset, prefs, steps, log_interval=0)
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"peak_rss_mib": peak_mib, "steps": dataset.num_steps}))


def memory_in_child(baseline: bool, steps: int, preset: str) -> dict[str, float]:
    args = [sys.executable, __file__, "--child-memory", "--steps", str(steps),
            "--preset", preset]
    if baseline:
        args.append("--baseline")
    out = subprocess.run(args, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    parser.add_argument("--train-steps", type=int, default=4, help="steps per timed round")
    parser.add_argument("--rounds", type=int, default=5,
                        help="alternating timed rounds (0 with --quality-steps: only that)")
    parser.add_argument("--memory-steps", type=int, default=5)
    parser.add_argument("--quality-steps", type=int, default=0,
                        help="also train fp32 and bf16 this many steps from one seed and "
                        "compare their HIM losses")
    parser.add_argument("--emulated-bf16", action="store_true",
                        help="with --quality-steps: run bf16 even where it is only emulated "
                        "(same arithmetic, slower)")
    parser.add_argument("--compiled-acting", action="store_true",
                        help="also time predict with compile=True against eager oppo-sb "
                        "(with --rounds 0: only that)")
    parser.add_argument("--child-memory", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--baseline", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--steps", type=int, default=5, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child_memory:
        child_memory(args.baseline, args.steps, args.preset)
        return

    device = resolve_device(args.device)
    auto = resolve_precision("auto", device)
    if device.type == "cuda":
        where = f"{torch.cuda.get_device_name(device)} (CUDA {torch.version.cuda})"
    else:
        where = (f"{cpu_description()}, {torch.get_num_threads()} threads, bf16 in hardware "
                 f"(AMX or AVX512-BF16): {'yes' if native_bf16(device) else 'no'}")
    print(f"torch {torch.__version__} on {where}; preset {args.preset}; auto picks {auto}")
    precisions = ["fp32", "bf16"] if native_bf16(device) else ["fp32"]
    size = 8192 if device.type == "cuda" else 2048
    peaks = {p: matmul_peak(device, torch.float32 if p == "fp32" else torch.bfloat16, size)
             for p in precisions}
    for p, peak in peaks.items():
        print(f"matmul peak ({p}, {size}^3): {peak / 1e9:.1f} GFLOP/s")
    if not native_bf16(device) and device.type == "cpu":
        slow = matmul_peak(device, torch.bfloat16, n=512, reps=2)
        print(f"bf16 not used: emulated here, {slow / 1e9:.1f} GFLOP/s at 512^3")

    config = OPPOConfig(**PRESETS[args.preset])
    dataset = synthetic_dataset(100, 1000)
    prefs = scripted_preferences(dataset, 1000, config.context_len, seed=0)
    if args.quality_steps:
        print(quality_row(config, dataset, prefs, str(device), args.quality_steps,
                          args.emulated_bf16))
    if args.compiled_acting:
        compiled_rows(config, str(device), auto, max(args.rounds, 5))
    if args.rounds == 0 and (args.quality_steps or args.compiled_acting):
        return
    rows: list[tuple[str, float, float, str]] = []
    flops = 0.0
    for precision in precisions:
        model = new_model(config, str(device), precision)
        if not flops:
            with FlopCounterMode(display=False) as counter:
                model.train_step(dataset, prefs)
            flops = counter.get_total_flops()

        def round_fast(model: OPPO = model) -> float:
            return seconds_per_call(lambda: model.train_step(dataset, prefs), args.train_steps,
                                    device, warmup=1)

        def round_base(model: OPPO = model) -> float:
            with baseline_mode(model):
                return seconds_per_call(lambda: model.train_step(dataset, prefs),
                                        args.train_steps, device, warmup=1)

        fast, base = alternating(round_fast, round_base, args.rounds)
        tag = f"{precision}{' = auto' if precision == auto else ''}"
        rows.append((f"training it/s ({tag})", 1 / fast, 1 / base, "higher"))
        print(f"training {precision}: {flops / 1e9:.1f} GFLOP per step; fraction of the "
              f"{precision} matmul peak: oppo-sb {flops / fast / peaks[precision]:.1%}, "
              f"baseline {flops / base / peaks[precision]:.1%}")

    model = new_model(config, str(device), "auto")  # as a user's: fp32 where bf16 is slower
    for n_envs, reps in ((1, 300), (16, 100), (64, 40)):
        fast, base = alternating(partial(acting_latency, model, n_envs, reps),
                                 partial(_baseline_act, model, n_envs, reps),
                                 max(args.rounds // 2, 1))
        here = acting_precision(auto, device, n_envs, 3 * config.context_len - 1,
                                config.embed_dim)
        rows.append((f"predict ms, batch {n_envs} (auto: {here})", fast * 1e3, base * 1e3,
                     "lower"))

    if device.type == "cpu":
        fast_mem = memory_in_child(False, args.memory_steps, args.preset)
        base_mem = memory_in_child(True, args.memory_steps, args.preset)
        rows.append((f"peak RSS MiB ({fast_mem['steps'] / 1e6:.0f}M-step dataset, fp32)",
                     fast_mem["peak_rss_mib"], base_mem["peak_rss_mib"], "lower"))

    print(f"\n{'figure':<44}{'oppo-sb':>10}{'baseline':>10}{'ratio':>8}")
    for name, ours, theirs, better in rows:
        ratio = ours / theirs if better == "higher" else theirs / ours
        print(f"{name:<44}{ours:>10.2f}{theirs:>10.2f}{ratio:>7.2f}x")
    print("(ratio > 1 means oppo-sb is better)")


def quality_row(config: OPPOConfig, dataset: TrajectoryDataset, prefs: PreferenceSet,
                device: str, steps: int, emulated: bool) -> str:
    """HIM loss (mean of the last 10% of steps) after ``steps`` steps in fp32 and in bf16,
    same seed, same batches, same dropout masks."""
    import oppo_sb.device

    if emulated:
        oppo_sb.device._cpu_flags = lambda: frozenset({"amx_bf16"})
    if not native_bf16(torch.device(device)):
        return "HIM loss fp32 vs bf16: skipped (no bf16 here; --emulated-bf16 runs it anyway)"
    losses = {}
    for precision in ("fp32", "bf16"):
        model = new_model(config, device, precision)
        torch.manual_seed(0)
        started = time.perf_counter()
        values = [model.train_step(dataset, prefs)["him_loss"] for _ in range(steps)]
        losses[precision] = (float(np.mean(values[-max(steps // 10, 1):])),
                             time.perf_counter() - started)
    (fp32, t32), (bf16, t16) = losses["fp32"], losses["bf16"]
    return (f"HIM loss after {steps} steps: fp32 {fp32:.4f} ({t32:.0f} s), bf16 {bf16:.4f} "
            f"({t16:.0f} s{', emulated' if emulated else ''}): bf16/fp32 {bf16 / fp32:.3f}")


def compiled_rows(config: OPPOConfig, device: str, precision: str, rounds: int) -> None:
    """predict with ``compile=True`` against eager oppo-sb, alternating, same weights."""
    eager = new_model(config, device, precision)
    compiled = new_model(config, device, precision)
    compiled.compile = True
    print(f"\n{'predict ms (' + precision + ')':<44}{'compiled':>10}{'eager':>10}{'ratio':>8}"
          f"{'compiling s':>13}")
    for n_envs, reps in ((1, 300), (16, 100), (64, 40)):
        started = time.perf_counter()
        acting_latency(compiled, n_envs, 1)  # both graphs: a padded start, a full window
        compiling = time.perf_counter() - started
        fast, base = alternating(partial(acting_latency, compiled, n_envs, reps),
                                 partial(acting_latency, eager, n_envs, reps), rounds)
        print(f"{'batch ' + str(n_envs):<44}{fast * 1e3:>10.2f}{base * 1e3:>10.2f}"
              f"{base / fast:>7.2f}x{compiling:>13.0f}")


def _baseline_act(model: OPPO, n_envs: int, reps: int) -> float:
    with baseline_mode(model):
        return acting_latency(model, n_envs, reps)


if __name__ == "__main__":
    main()

"""Time the local build of a task's medium and medium-replay datasets and describe them.

    python benchmarks/build_cost.py hopper

Prints wall time, training steps to "medium", and per dataset its episodes, steps, return
statistics and size on disk. Uses the local Minari store (MINARI_DATASETS_PATH).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from oppo_sb.envs.build import Budget, Builder
from oppo_sb.errors import OPPOError


def folder_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task", default="hopper", nargs="?")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--medium-steps", type=int, default=Budget.medium_steps)
    parser.add_argument("--n-envs", type=int, default=Budget.n_envs,
                        help="training envs stepped together")
    parser.add_argument("--algorithm", help="ppo or sac (default: the task's)")
    parser.add_argument("--workdir", default=None, help="checkpoint folder (default: the "
                        "builder's; an existing one resumes)")
    args = parser.parse_args()
    started = time.perf_counter()
    def progress(message: str) -> None:
        print(f"[{time.perf_counter() - started:7.0f}s] {message}", flush=True)

    budget = Budget(medium_steps=args.medium_steps, algorithm=args.algorithm,
                    n_envs=args.n_envs)
    builder = Builder(args.task, budget, seed=args.seed, workdir=args.workdir,
                      progress=progress)
    try:
        out = builder.build(["medium", "medium-replay"])
    except OPPOError as exc:  # e.g. the datasets already exist: one line, not a traceback
        raise SystemExit(f"build_cost: {exc}") from None
    elapsed = time.perf_counter() - started
    state = builder._state()
    print(f"\n{args.task}: built medium + medium-replay in {elapsed / 60:.1f} min; behaviour "
          f"policy ({builder.algorithm}) trained {state.trained_steps} steps to evaluation "
          f"return {state.evaluations[-1][1]:.1f} (target {builder.target:.1f})")
    print(f"{'dataset':<36}{'episodes':>9}{'steps':>10}{'return mean':>12}{'std':>8}"
          f"{'min':>8}{'max':>8}{'MiB':>7}")
    for dataset in out.values():
        returns = np.array([e.rewards.sum() for e in dataset.iterate_episodes()])
        size = folder_size(Path(dataset.spec.data_path).parent) / 2**20
        print(f"{dataset.id:<36}{dataset.total_episodes:>9}{dataset.total_steps:>10}"
              f"{returns.mean():>12.1f}{returns.std():>8.1f}{returns.min():>8.1f}"
              f"{returns.max():>8.1f}{size:>7.1f}")


if __name__ == "__main__":
    main()

"""What scheduling a grid on Ray costs against the harness's local pool, on this machine.

    python benchmarks/ray_overhead.py                 # 8 runs of a 2 s stand-in job, 2 at once

Both schedulers run the same grid through ``harness.py run``'s own code (``command_run``),
each run a child process that sleeps and prints its row, so the difference in wall time is
the scheduling: starting Ray, shipping each task, and Ray's worker processes.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness

JOB = """import json, sys, time
spec = json.loads(sys.argv[1])
time.sleep(float(sys.argv[2]))
print(json.dumps([{**spec, "score": 0.0, "normalized": 0.0}]))
"""


def one_grid(scheduler: str, runs: int, seconds: float, folder: Path) -> float:
    job = folder / "job.py"
    job.write_text(JOB)
    results = folder / f"{scheduler}-{time.time_ns()}.jsonl"

    def job_command(spec: harness.RunSpec) -> tuple[list[str], dict[str, str]]:
        import dataclasses

        return ([sys.executable, str(job), json.dumps(dataclasses.asdict(spec)), str(seconds)],
                dict(os.environ))

    harness.job_command = job_command
    harness.data_stamp = lambda dataset: ({"episodes": 1, "steps": 1}, "Hopper-v5")
    args = harness.arguments().parse_args([
        "run", "--methods", "bc", "--datasets", "hopper-medium", "--labels", "1000",
        "--seeds", ",".join(map(str, range(runs))), "--steps", "1", "--checkpoint-every", "0",
        "--results", str(results), "--jobs", str(os.cpu_count() or 1),
        "--scheduler", scheduler])
    args.address = None  # Ray on this machine, whatever RAY_ADDRESS says
    started = time.perf_counter()
    harness.command_run(args)
    wall = time.perf_counter() - started
    assert len(harness.load_results(results)) == runs
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    walls: dict[str, list[float]] = {"local": [], "ray": []}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.rounds):
            for scheduler in walls:
                walls[scheduler].append(one_grid(scheduler, args.runs, args.seconds, Path(tmp)))
    ideal = args.runs * args.seconds / (os.cpu_count() or 1)
    local, ray = (statistics.median(walls[s]) for s in ("local", "ray"))
    print(f"{args.runs} runs of {args.seconds:.1f} s on {os.cpu_count()} cores (ideal "
          f"{ideal:.1f} s), median of {args.rounds}: local pool {local:.1f} s, Ray {ray:.1f} s "
          f"(Ray started here each time), overhead {ray - local:+.1f} s "
          f"({(ray - local) / args.runs:+.2f} s per run)")


if __name__ == "__main__":
    main()

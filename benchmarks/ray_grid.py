"""The harness's runs as Ray tasks: on this machine's cores, or on a cluster (``--address``).

Each run is one task asking for its threads as CPUs (and ``--gpus-per-run``); the task runs
the same ``harness.py job`` child process as the local scheduler, on whichever node Ray
picks, so every node needs the project (and the datasets) at the same paths, and the runs
folder (``benchmarks/runs``, where checkpoints live) on storage all nodes share. A task whose
worker dies is retried by Ray and resumes from the run's last checkpoint; only the driver
appends results, once per finished run.
"""

from __future__ import annotations

import socket
from collections.abc import Callable
from typing import Any

RETRIES = 3
"""Times Ray reruns a run whose worker or node died (a run that fails by itself is not
retried: it would fail again)."""


def _run_remote(launch: Callable[..., list[dict[str, Any]]], failure: type[Exception],
                argv: list[str], env: dict[str, str]) -> list[dict[str, Any]]:
    try:
        return launch(argv, env)
    except failure as exc:
        raise RuntimeError(f"on {socket.gethostname()}: {exc}") from None


def connect(address: str | None) -> Any:
    """Ray here (all cores) or the cluster at ``address``; a failure is one line."""
    import os

    from oppo_sb.cli.tuning import connect_ray
    from oppo_sb.errors import OPPOError

    try:
        return connect_ray(address, num_cpus=os.cpu_count())
    except OPPOError as exc:
        raise SystemExit(f"error: {exc}") from None


def run_on_ray(specs: list[Any], address: str | None, gpus: float,
               job_command: Callable[[Any], tuple[list[str], dict[str, str]]],
               launch: Callable[..., list[dict[str, Any]]], failure: type[Exception],
               begin: Callable[[Any], None], finish: Callable[[Any, list[dict[str, Any]]], None],
               fail: Callable[[Any, str], None], say: Callable[[str], None]) -> None:
    """Run ``specs`` as Ray tasks (the harness passes its own job_command / launch / failure),
    calling begin / finish / fail / say on the driver as the local scheduler does."""
    import sys

    if not specs:
        return
    ray = connect(address)
    from ray import cloudpickle

    for module in {__name__, launch.__module__}:  # the workers cannot import benchmarks/
        if module != "__main__":
            cloudpickle.register_pickle_by_value(sys.modules[module])
    cluster = ray.cluster_resources()
    say(f"Ray: {len(ray.nodes())} node(s), {cluster.get('CPU', 0):.0f} CPUs, "
        f"{cluster.get('GPU', 0):.0f} GPUs")
    task = ray.remote(_run_remote)
    pending = {}
    try:
        for spec in specs:
            argv, env = job_command(spec)
            ref = task.options(num_cpus=spec.threads, num_gpus=gpus, max_retries=RETRIES,
                               retry_exceptions=False).remote(launch, failure, argv, env)
            pending[ref] = spec
            begin(spec)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            spec = pending.pop(ready[0])
            try:
                rows = ray.get(ready[0])
            except ray.exceptions.RayTaskError as exc:
                cause = exc.cause if getattr(exc, "cause", None) is not None else exc
                fail(spec, str(cause).strip().splitlines()[-1])
            except ray.exceptions.RayError as exc:  # worker or node lost more than RETRIES
                fail(spec, f"{type(exc).__name__}: {str(exc).strip().splitlines()[0]}")
            else:
                finish(spec, rows)
    finally:
        ray.shutdown()

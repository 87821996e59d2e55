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
        return launch(None, argv, env)
    except failure as exc:
        raise RuntimeError(f"on {socket.gethostname()}: {exc}") from None


def connect(address: str | None) -> Any:
    """``ray.init`` here (all cores) or on the cluster at ``address``; one line if unreachable.
    Ray here, or a cluster on 127.0.0.1, keeps all its traffic on the loopback address."""
    import os

    if address is None or address.split(":")[0] in ("127.0.0.1", "localhost"):
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # before ray's import
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    if address and address != "auto":
        host, _, port = address.rpartition(":")
        try:
            socket.create_connection((host, int(port)), timeout=5).close()
        except (OSError, ValueError) as exc:  # ray.init itself would wait for minutes
            raise SystemExit(f"error: cannot reach the Ray cluster at {address} "
                             f"({type(exc).__name__}: {exc}); start it with 'ray start "
                             "--head' or pass another --address") from None
    try:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False,
                     log_to_driver=False)
    except (ConnectionError, TimeoutError, RuntimeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise SystemExit(f"error: cannot reach the Ray cluster at {address} ({first}); start it "
                         "with 'ray start --head' or pass another --address") from None
    return ray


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

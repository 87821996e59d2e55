"""Hyperparameter search for OPPO with Ray Tune (``pip install "oppo-sb[ray]"``).

Each trial trains one configuration in ``rungs`` chunks and reports the evaluation score
(D4RL-normalised where the dataset has reference scores, else the mean return) after each;
ASHA stops the worst trials early. A trial's checkpoint is its model file (``model.zip``,
no pickle), so a restarted trial continues it. The default configuration is always one of
the trials, so the best found is never worse than it on the search's own measure.
"""

from __future__ import annotations

import csv
import io
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from oppo_sb.config import OPPOConfig
from oppo_sb.errors import OPPOError

SPACE = {"alpha": (0.01, 1.0), "beta": (0.01, 1.0), "z_star_lr": (1e-4, 1e-2),
         "learning_rate": (1e-5, 1e-3)}
"""Searched fields and their log-uniform ranges (the public OPPO code searched alpha, beta
and z*'s learning rate)."""


@dataclass
class TuneResult:
    best: dict[str, Any] | None
    """The best finished trial's full OPPOConfig fields (None: no trial finished)."""
    best_score: float | None
    trials: list[dict[str, Any]]
    """One mapping per trial: id, searched values, score, steps, status, error."""


def _trainable(params: dict[str, Any]) -> None:
    """One trial (runs in a Ray Tune worker)."""
    import torch
    from ray import tune

    from oppo_sb import OPPO, PreferenceSet
    from oppo_sb.envs.evaluation import evaluate_returns
    from oppo_sb.minari_io import as_trajectory_dataset, normalized_score

    torch.set_num_threads(1)
    job = params["_job"]
    data = as_trajectory_dataset(job["dataset"])
    prefs = PreferenceSet.load(job["preferences"])
    config = OPPOConfig.from_dict({**job["base"], **{k: params[k] for k in SPACE}})
    checkpoint = tune.get_checkpoint()
    if checkpoint is not None:
        with checkpoint.as_directory() as folder:
            model = OPPO.load(Path(folder) / "model.zip", device="cpu")
    else:
        model = OPPO(data.observation_space, data.action_space, config, seed=job["seed"],
                     device="cpu")
    steps, rungs = job["steps"], job["rungs"]
    env_id = data.env_spec.id if data.env_spec is not None else job["env"]
    for rung in range(model.num_timesteps * rungs // steps, rungs):
        target = steps * (rung + 1) // rungs
        model.learn(data, prefs, target - model.num_timesteps, reset_num_timesteps=False,
                    log_interval=0)
        returns = evaluate_returns(model, env_id, job["episodes"], job["eval_seed"],
                                   n_envs=min(job["episodes"], 5))
        raw = float(returns.mean())
        normalised = normalized_score(raw, data.ref_scores)
        with tempfile.TemporaryDirectory() as folder:
            model.save(Path(folder) / "model.zip")
            tune.report({"score": raw if normalised is None else normalised, "return": raw,
                         "step": model.num_timesteps},
                        checkpoint=tune.Checkpoint.from_directory(folder))


def search(dataset: str, preferences: str | os.PathLike[str], trials: int, steps: int,
           output: str | os.PathLike[str], base: OPPOConfig | None = None, rungs: int = 4,
           episodes: int = 5, seed: int = 0, address: str | None = None,
           cpus_per_trial: float = 1.0) -> TuneResult:
    """Search :data:`SPACE` over ``trials`` configurations of ``steps`` gradient steps each;
    Tune's files go under ``output``. Returns the best configuration and every trial."""
    ray_environment(address)
    try:
        from ray import tune
        from ray.tune.schedulers import ASHAScheduler
        from ray.tune.search import BasicVariantGenerator
    except ImportError:
        raise OPPOError("oppo-sb tune needs Ray Tune: pip install 'oppo-sb[ray]'") from None
    from oppo_sb import PreferenceSet
    from oppo_sb.minari_io import as_trajectory_dataset

    if trials < 1 or steps < 1 or rungs < 1 or episodes < 1 or steps < rungs:
        raise OPPOError("need --trials, --steps, --rungs and --episodes >= 1 and --steps >= "
                        "--rungs")
    base = base or OPPOConfig()
    data = as_trajectory_dataset(dataset)  # fail here, once, not in every trial
    prefs = PreferenceSet.load(preferences)
    prefs.validate(data)
    if data.env_spec is None:
        raise OPPOError(f"{dataset} records no environment to evaluate trials in")
    job = {"dataset": dataset, "preferences": str(Path(preferences).resolve()),
           "base": base.to_dict(), "steps": steps, "rungs": rungs, "episodes": episodes,
           "seed": seed, "eval_seed": 1000, "env": data.env_spec.id}
    # Trials read the dataset store the driver reads, wherever they run.
    ray = connect_ray(address, {k: os.environ[k] for k in ("MINARI_DATASETS_PATH",)
                                if k in os.environ})

    space: dict[str, Any] = {k: tune.loguniform(lo, hi) for k, (lo, hi) in SPACE.items()}
    space["_job"] = job
    default = {k: getattr(base, k) for k in SPACE}
    tuner = tune.Tuner(
        tune.with_resources(_trainable, {"cpu": cpus_per_trial}),
        param_space=space,
        tune_config=tune.TuneConfig(
            metric="score", mode="max", num_samples=trials,
            scheduler=ASHAScheduler(time_attr="training_iteration", max_t=rungs,
                                    grace_period=1, reduction_factor=2),
            search_alg=BasicVariantGenerator(points_to_evaluate=[default],
                                             random_state=seed)),
        run_config=tune.RunConfig(storage_path=str(Path(output).resolve()), name="tune",
                                  verbose=0))
    try:
        grid = tuner.fit()
    finally:
        ray.shutdown()
    rows: list[dict[str, Any]] = []
    for k in range(len(grid)):
        result = grid[k]
        metrics = result.metrics or {}
        rows.append({"trial": k, **{name: (result.config or {}).get(name) for name in SPACE},
                     "score": metrics.get("score"), "steps": metrics.get("step"),
                     "status": "error" if result.error else (
                         "finished" if metrics.get("step") == steps else "stopped early"),
                     "error": str(result.error).strip().splitlines()[-1] if result.error
                     else ""})
    scored = [r for r in rows if r["score"] is not None and r["status"] == "finished"]
    if not scored:
        return TuneResult(None, None, rows)
    best = max(scored, key=lambda r: float(r["score"]))
    return TuneResult({**base.to_dict(), **{k: best[k] for k in SPACE}}, float(best["score"]),
                      rows)


def ray_environment(address: str | None) -> None:
    """Settings Ray reads when it is first imported: Ray here, or a cluster on 127.0.0.1,
    keeps its traffic on the loopback address; no usage statistics."""
    if address is None or address.split(":")[0] in ("127.0.0.1", "localhost"):
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")


def connect_ray(address: str | None, env_vars: dict[str, str] | None = None,
                num_cpus: int | None = None) -> Any:
    """``ray.init`` on a Ray of its own here (even where another one runs), or on the cluster
    at ``address``, and return the ``ray`` module. An unreachable address is one OPPOError
    within seconds (``ray.init`` itself waits for minutes); see :func:`ray_environment`.
    ``env_vars`` reach every worker."""
    import socket

    ray_environment(address)
    if address and address != "auto":
        host, _, port = address.rpartition(":")
        try:
            socket.create_connection((host, int(port)), timeout=5).close()
        except (OSError, ValueError) as exc:
            raise OPPOError(f"cannot reach the Ray cluster at {address} ({exc}); start it "
                            "with 'ray start --head' or pass another --address") from None
    import ray

    runtime_env = {"env_vars": env_vars or {}}
    try:
        if address:
            ray.init(address=address, log_to_driver=False, runtime_env=runtime_env)
        else:
            ray.init(address="local", num_cpus=num_cpus, log_to_driver=False,
                     include_dashboard=False, runtime_env=runtime_env)
    except (ConnectionError, TimeoutError, RuntimeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise OPPOError(f"cannot start or reach Ray at {address or 'this machine'} ({first}); "
                        "start it with 'ray start --head' or pass another --address") from None
    return ray


def trials_csv(rows: list[dict[str, Any]]) -> bytes:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, ["trial", *SPACE, "score", "steps", "status", "error"],
                            lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue().encode()

"""A training run from data to model file, resumable: what ``oppo-sb train`` and the
benchmark harness both run."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from oppo_sb.config import OPPOConfig
from oppo_sb.data import TrajectoryDataset
from oppo_sb.errors import OPPOError
from oppo_sb.oppo import OPPO
from oppo_sb.preferences import PreferenceSet
from oppo_sb.save_util import model_path


def checkpoint_file(output: str | os.PathLike[str]) -> Path:
    """Where :func:`train` keeps the checkpoint of a run that writes ``output``."""
    final = model_path(output)
    return final.with_name(final.stem + ".ckpt.zip")


def train(data: TrajectoryDataset, prefs: PreferenceSet, config: OPPOConfig,
          total_steps: int, output: str | os.PathLike[str], *, seed: int = 0,
          device: str = "auto", precision: str = "auto",
          resume: str | os.PathLike[str] | None = None, checkpoint_every: int = 0,
          callback: Any = None, logger: Any = None, progress_bar: bool = False,
          after_chunk: Callable[[OPPO, float], None] | None = None) -> OPPO:
    """Train until the model has ``total_steps`` gradient steps, then save it to ``output``.

    :param resume: continue the model in this file (its own config; ``config`` unused)
    :param checkpoint_every: learn in chunks of this many steps and save
        :func:`checkpoint_file` after each; the same call made again continues from that
        checkpoint bit-exactly (every RNG is in the file), and it is removed once ``output``
        is written. 0: one chunk, no checkpoint.
    :param callback: SB3 callbacks, as :meth:`OPPO.learn` takes them
    :param after_chunk: called with the model and the chunk's seconds after each chunk
        (its checkpoint already saved; the harness evaluates there)
    """
    ckpt = checkpoint_file(output)
    if checkpoint_every and ckpt.exists():
        model = OPPO.load(ckpt, device=device, precision=precision)
        if model.config != config:
            raise OPPOError(f"{ckpt} was trained with another config; delete it to start "
                            "this run again, or pass the config it was started with")
    elif resume is not None:
        model = OPPO.load(Path(resume), device=device, precision=precision)
        if model.dataset_id is not None and data.dataset_id != model.dataset_id:
            raise OPPOError(f"--resume continues training on the model's dataset "
                            f"{model.dataset_id!r} (its state normalisation comes from it), "
                            f"not {data.dataset_id!r}; pass --dataset minari:{model.dataset_id}")
    else:
        model = OPPO(data.observation_space, data.action_space, config, seed=seed,
                     device=device, precision=precision)
    if logger is not None:
        model.set_logger(logger)
    model._check_data(data, prefs)  # before anything is written, also when no step is left
    every = checkpoint_every or max(total_steps - model.num_timesteps, 1)
    done = model.num_timesteps >= total_steps
    while not done:
        target = min(model.num_timesteps + every, total_steps)
        started = time.perf_counter()
        model.learn(data, prefs, target - model.num_timesteps, callback=callback,
                    progress_bar=progress_bar, reset_num_timesteps=False,
                    log_interval=100 if logger is not None else 0)
        seconds = time.perf_counter() - started
        # the last chunk, or a callback stopped training early
        done = model.num_timesteps >= total_steps or model.num_timesteps < target
        if not done:
            model.save(ckpt)
        if after_chunk is not None:
            after_chunk(model, seconds)
    model.save(model_path(output))
    ckpt.unlink(missing_ok=True)
    return model

"""OPPO: Offline Preference-guided Policy Optimization (Kang et al., ICML 2023).

Three learned parts: the hindsight-information encoder ``encoder`` (I_theta), the contextual
policy ``policy`` (pi(a | s, z)) and the optimal context ``z_star``. One training iteration
(``train_step``) is the paper's Algorithm 1:

1. encoder + policy step on  L_HIM + alpha * L_PM(z* fixed) + beta * L_norm
2. z* step on L_PM, reusing step 1's embeddings (detached).

At deployment the policy is conditioned on z* in every context token of its window.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    ConvertCallback,
    EvalCallback,
    ProgressBarCallback,
    StopTrainingOnMaxEpisodes,
)
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import configure_logger
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    VecEnv,
    VecEnvWrapper,
    unwrap_vec_normalize,
)
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from oppo_sb import __version__
from oppo_sb.config import OPPOConfig
from oppo_sb.data import Batch, TrajectoryDataset
from oppo_sb.device import (
    acting_precision,
    autocast,
    resolve_device,
    resolve_precision,
    system_info,
)
from oppo_sb.errors import OPPOError
from oppo_sb.history import HISTORY_KEYS, ContextBuffer
from oppo_sb.minari_io import as_trajectory_dataset
from oppo_sb.nets import ContextPolicy, HindsightEncoder, acting_forward
from oppo_sb.preferences import PreferenceSet, as_preference_set
from oppo_sb.save_util import (
    Field,
    ModelTarget,
    apply_fields,
    dump_fields,
    read_declared,
    write_model,
)
from oppo_sb.spaces import flat_box, flatten, is_flat, layout

FILE_FIELDS = (
    Field("config", "config"), Field("observation_space", "box"),
    Field("env_observation_space", "space"),
    Field("action_space", "box"), Field("seed", "seed"),
    Field("state_mean", "numbers", size="observation_space"),
    Field("state_std", "positive", size="observation_space"),
    Field("stats_fitted", "flag", "_stats_fitted"), Field("num_timesteps", "integer"),
    Field("dataset_id", "text"), Field("env_id", "text"), Field("ref_scores", "pair"),
    Field("rng_state", "rng", "_rng"), Field("trained_precision", "precision"))
"""What a model file's ``data`` holds besides its format version (save and load use it)."""
CONSTRUCTOR_FIELDS = ("config", "observation_space", "env_observation_space", "action_space",
                      "seed")
PARAMETER_OBJECTS = ("encoder", "policy", "z_star", "state_stats", "optimizer",
                     "z_star.optimizer")
"""What ``get_parameters`` returns and ``set_parameters`` takes, by name."""
PENDING_CALLS = 8
"""Stateless predict calls whose state may still come back as an explicit-state loop's."""
HELD_OUT_EVAL_PAIRS = 512
"""Held-out decided pairs scored at each log dump (a fixed subset keeps logging cheap)."""


@dataclass
class TensorBatch:
    """A :class:`Batch` on the model's device with normalised states."""

    states: torch.Tensor
    actions: torch.Tensor
    timesteps: torch.Tensor
    mask: torch.Tensor
    padded: bool = True
    """False only when every step is real (known on the host, so checking costs no device
    sync and leaves no data-dependent branch in a compiled graph)."""

    @property
    def attention_mask(self) -> torch.Tensor | None:
        """What the networks take: the mask, or None when nothing is padded."""
        return self.mask if self.padded else None

    def rows(self, part: slice) -> TensorBatch:
        return TensorBatch(self.states[part], self.actions[part], self.timesteps[part],
                           self.mask[part], self.padded)


# ------------------------------------------------------------------------------------ losses
def him_loss(predicted: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Hindsight information matching: MSE of reconstructed actions over real steps only.
    predicted, actions (B,T,A); mask (B,T)."""
    weights = mask.unsqueeze(-1).to(predicted.dtype)
    squared = (predicted - actions).pow(2) * weights
    return squared.sum() / (weights.sum() * predicted.shape[-1]).clamp_min(1.0)


def preference_loss(z_star: torch.Tensor, z_pos: torch.Tensor, z_neg: torch.Tensor,
                    weight: torch.Tensor, margin: float) -> torch.Tensor:
    """Triplet loss max(l2(z*, z+) - l2(z*, z-) + m, 0), averaged over weighted pairs.
    z_star (Z,), z_pos / z_neg (P,Z), weight (P,) in [0, 1]; ties have weight 0, and an
    all-tie batch gives exactly zero."""
    d_pos = (z_pos - z_star).norm(dim=-1)
    d_neg = (z_neg - z_star).norm(dim=-1)
    hinge = F.relu(d_pos - d_neg + margin)
    return (hinge * weight).sum() / (weight > 0).sum().clamp_min(1)


def norm_loss(z: torch.Tensor) -> torch.Tensor:
    """(||z|| - 1)^2 averaged over the batch; keeps embeddings near the unit shell."""
    return (z.norm(dim=-1) - 1.0).pow(2).mean()


def order_pairs(z_i: torch.Tensor, z_j: torch.Tensor,
                y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(z+, z-, weight) from a labelled pair: y = P(j preferred); weight |2y - 1|."""
    j_better = (y > 0.5).unsqueeze(-1)
    z_pos = torch.where(j_better, z_j, z_i)
    z_neg = torch.where(j_better, z_i, z_j)
    return z_pos, z_neg, (2 * y - 1).abs()


# ------------------------------------------------------------------------------------- model
class OPPO:
    """OPPO with the stable-baselines3 model interface.

    :param env: a gymnasium env, env id (made with ``gymnasium.make``, as SB3 takes one) or
        VecEnv (used for ``get_env`` and evaluation callbacks), or an observation space, in
        which case ``action_space`` is required. Observations may be
        structured (Dict, Tuple, a Box of any shape, Discrete; e.g. Minari's mazes): the
        networks read them flattened as ``gymnasium.spaces.flatten`` does
        (``observation_space``, the flat Box) and ``predict`` takes them as the env returns
        them (``env_observation_space``)
    :param action_space: the action space when ``env`` is a space
    :param config: hyperparameters; keyword ``overrides`` replace single fields
    :param seed: seeds network initialisation, sampling and dropout (same seed, same weights)
    :param device: ``"cpu"``, ``"cuda"`` (``"cuda:N"``) or ``"auto"`` (CUDA where present)
    :param precision: ``"auto"`` (bf16 where the device has bf16 arithmetic: AMX or
        AVX512-BF16 on a CPU, compute capability >= 8.0 on a GPU; fp32 elsewhere), ``"fp32"``
        or ``"bf16"`` (matrix products under bf16 autocast; weights, optimiser state and losses
        stay fp32). Chosen per machine: a model file records what it was trained with, and
        loads in whatever ``precision`` the new machine resolves. Under ``"auto"`` a
        ``predict`` batch too small for bf16 to pay on a CPU (a single env at the paper's
        sizes) runs in fp32 (:data:`oppo_sb.device.BF16_ACTING_MIN_WORK`); ``"bf16"`` acts in
        bf16 whatever the batch
    :param compile: run ``predict``'s arithmetic through ``torch.compile`` (inductor; needs a
        C++ compiler). Acting only: each new batch size, and a history with or without
        padding, compiles once (22 to 29 s measured on a 2-core CPU); on that CPU it then
        acts level with eager (0.98x to 1.05x), so it is kept for GPUs (not measured there
        yet); training stays eager, which measured faster than compiled
        (``benchmarks/SPEED.md``)
    :param verbose: 1 prints SB3 log tables to stdout
    :param tensorboard_log: folder for tensorboard logs, or None
    """

    def __init__(self, env: Any, action_space: gym.spaces.Space[Any] | None = None,
                 config: OPPOConfig | None = None, *, seed: int | None = None,
                 device: str = "auto", precision: str = "auto", compile: bool = False,
                 verbose: int = 0, tensorboard_log: str | None = None,
                 **overrides: Any) -> None:
        self.env: VecEnv | None = None
        if isinstance(env, gym.spaces.Space):
            if action_space is None:
                raise OPPOError("OPPO(observation_space, action_space): give the action space")
            observation_space = env
        else:
            self.env = _as_vec_env(env)
            observation_space, action_space = self.env.observation_space, self.env.action_space
        observation_space = ContextBuffer.step_space(observation_space)
        if not is_flat(action_space):
            raise OPPOError(f"OPPO needs a flat Box action space, got {action_space}")
        self.env_observation_space = None if is_flat(observation_space) else observation_space
        """The env's structured observation space (Dict, Tuple, ...) that ``predict``
        flattens, or None when the env's observations are flat already."""
        observation_space = flat_box(observation_space)
        assert isinstance(action_space, gym.spaces.Box)
        if not (np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()):
            raise OPPOError("OPPO needs a bounded action space (finite low and high); rescale "
                            "actions, e.g. with gymnasium.wrappers.RescaleAction")
        self.observation_space = observation_space
        self.action_space = action_space
        if isinstance(config, dict):
            config = OPPOConfig.from_dict(config)
        if config is not None and not isinstance(config, OPPOConfig):
            raise OPPOError(f"config must be an OPPOConfig or a dict of its fields, got "
                            f"{type(config).__name__}")
        self.config = (config or OPPOConfig()).replace(**overrides) if overrides \
            else (config or OPPOConfig())
        _check_seed(seed)
        self.seed = int(np.random.default_rng().integers(2**31)) if seed is None else int(seed)
        self.device = resolve_device(device)
        self.precision = resolve_precision(precision, self.device)
        """The precision this model computes in here: ``"fp32"`` or ``"bf16"``."""
        self._auto_precision = precision == "auto"  # acts in fp32 where bf16 is slower
        self.trained_precision: str | None = None
        """The precision of the last ``learn`` (also when it ran on another machine)."""
        self.compile = bool(compile)
        self._compiled_policy: Any = None
        self.verbose = verbose
        self.tensorboard_log = tensorboard_log
        self.num_timesteps = 0
        self.dataset_id: str | None = None
        self.env_id: str | None = None
        """Gymnasium id of the dataset's environment, when the dataset records one."""
        self.ref_scores: tuple[float, float] | None = None
        """The dataset's (ref_min_score, ref_max_score), for normalised scores."""
        self._env_spec: Any = None
        self._custom_logger = False
        self._logger: Logger | None = None
        self._context: torch.Tensor | None = None
        self._history: ContextBuffer | None = None
        """The rolling history of stateless ``predict`` calls (the batch last seen)."""
        self._pending: list[tuple[tuple[np.ndarray, ...], ContextBuffer | None]] = []
        """(state returned, history before) of the latest stateless calls, newest last."""

        obs_dim, act_dim = observation_space.shape[0], action_space.shape[0]
        self.state_mean = np.zeros(obs_dim, np.float32)
        self.state_std = np.ones(obs_dim, np.float32)
        self._stats_fitted = False
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            cfg = self.config
            low = torch.as_tensor(action_space.low, dtype=torch.float32)
            high = torch.as_tensor(action_space.high, dtype=torch.float32)
            self.encoder = HindsightEncoder(obs_dim, act_dim, cfg).to(self.device)
            self.policy = ContextPolicy(obs_dim, act_dim, cfg, low, high).to(self.device)
            z0 = torch.randn(cfg.z_dim)
            self.z_star = torch.nn.Parameter((z0 / z0.norm()).to(self.device))
            self._torch_rng = torch.get_rng_state()
        self._rng = np.random.default_rng(self.seed)
        # The fused AdamW updates every tensor in one kernel instead of ~10 ops per tensor.
        # One parameter group when both networks follow one schedule, else [encoder, policy].
        groups = [[*self.encoder.parameters(), *self.policy.parameters()]] if cfg.encoder_warmup \
            else [list(self.encoder.parameters()), list(self.policy.parameters())]
        self.optimizer = torch.optim.AdamW([{"params": g} for g in groups], lr=cfg.learning_rate,
                                           weight_decay=cfg.weight_decay, fused=True)
        self.z_optimizer = torch.optim.AdamW([self.z_star], lr=cfg.z_star_lr,
                                             weight_decay=cfg.z_star_weight_decay, fused=True)
        # The fused step bumps no version counter: tell the policy's acting copies.
        policy = self.policy
        self.optimizer.register_step_post_hook(lambda *_: policy.weights_changed())

    # ------------------------------------------------------------------ SB3 model interface
    def get_env(self) -> VecEnv | None:
        """The env given at construction, or the dataset's own env once ``learn`` saw one.
        It tells :meth:`predict` which of its envs begin an episode with the observations it
        returns, so SB3's ``obs = env.reset(); action, _ = model.predict(obs); obs, _, dones,
        _ = env.step(action)`` loop needs no ``episode_start``."""
        if self.env is None and self._env_spec is not None:
            try:
                self.env = EpisodeStarts(DummyVecEnv([lambda: gym.make(self._env_spec)]))
            except (gym.error.Error, ImportError):  # the dataset's env is not installed here
                self._env_spec = None
        return self.env

    def set_env(self, env: Any) -> None:
        """Use ``env`` from now on (as SB3's): its observations (or, under
        ``HistoryWrapper``, each step's) must be laid out as the model's, its actions sized
        as the model's."""
        vec = _as_vec_env(env)
        step = ContextBuffer.step_space(vec.observation_space)
        own = self.observation_space if step is not vec.observation_space \
            else self.env_observation_space or self.observation_space
        if layout(step) != layout(own) or vec.action_space.shape != self.action_space.shape:
            raise OPPOError(f"the env's spaces ({vec.observation_space}, {vec.action_space}) "
                            f"differ from the model's ({own}, {self.action_space}); give an "
                            "env like the one the model was trained for")
        self.env = vec

    def get_vec_normalize_env(self) -> None:
        return None

    def set_random_seed(self, seed: int | None = None) -> None:
        """Restart the training streams (window and pair sampling, dropout) and the action
        space's sampling from ``seed``, as SB3's: the same seed and data, then the same
        ``learn``. None changes nothing. Weights are not re-initialised; global RNGs are
        left alone (OPPO draws from its own)."""
        if seed is None:
            return
        _check_seed(seed)
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)
        self._torch_rng = torch.Generator().manual_seed(self.seed).get_state()
        self.action_space.seed(self.seed)

    @property
    def logger(self) -> Logger:
        if self._logger is None:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, "OPPO", True)
        return self._logger

    def set_logger(self, logger: Logger) -> None:
        """Use a custom SB3 logger (e.g. ``stable_baselines3.common.logger.configure``)."""
        self._logger = logger
        self._custom_logger = True

    # ------------------------------------------------------------------------------ learning
    def learn(self, dataset: Any = None, preferences: Any = None, total_steps: int | None = None,
              callback: Any = None, log_interval: int = 100, tb_log_name: str = "OPPO",
              reset_num_timesteps: bool = True, progress_bar: bool = False, *,
              total_timesteps: int | None = None) -> OPPO:
        """Train on ``dataset`` (MinariDataset, Minari id or TrajectoryDataset) with
        ``preferences`` (an ``oppo-prefs`` path or PreferenceSet) for ``total_steps``
        gradient steps (default 100,000, the paper's; ``total_timesteps``, SB3's name, is
        taken as the same). Callbacks see one ``on_step`` per gradient step."""
        if dataset is None or preferences is None:
            missing = " and ".join(n for n, v in (("dataset", dataset),
                                                  ("preferences", preferences)) if v is None)
            raise OPPOError(f"learn needs the {missing}: OPPO learns offline, e.g. "
                            "model.learn(data, prefs, total_steps=...) with prefs from "
                            "oppo_sb.scripted_preferences(data, ...) or an oppo-prefs path")
        if total_steps is not None and total_timesteps is not None \
                and total_steps != total_timesteps:
            raise OPPOError(f"total_steps={total_steps!r} and total_timesteps="
                            f"{total_timesteps!r} disagree; give one of them")
        total_steps = next((n for n in (total_steps, total_timesteps) if n is not None), 100_000)
        if isinstance(total_steps, bool) or not isinstance(total_steps, int | np.integer) \
                or total_steps < 0:
            raise OPPOError(f"total_steps must be an integer >= 0, got {total_steps!r}")
        if isinstance(log_interval, bool) or not isinstance(log_interval, int | np.integer):
            raise OPPOError(f"log_interval must be an integer (0: no progress records), got "
                            f"{log_interval!r}")
        callback, bar_asked = _offline_callback(_as_callback(callback))
        progress_bar = progress_bar or bar_asked
        data = as_trajectory_dataset(dataset)
        prefs = as_preference_set(preferences)
        self._check_data(data, prefs)
        if not self._stats_fitted and self.config.normalize_states:
            self.state_mean, self.state_std = data.state_stats()
        self._stats_fitted = True
        self.dataset_id = data.dataset_id
        self.ref_scores = data.ref_scores or self.ref_scores
        if data.env_spec is not None:
            self.env_id = data.env_spec.id
            if self.env is None:
                self._env_spec = data.env_spec
        self.reset()  # actions from before training are no history of this policy
        self.trained_precision = self.precision
        train_prefs, val_prefs = self.split_preferences(prefs)
        if reset_num_timesteps:
            self.num_timesteps = 0
        if not self._custom_logger:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, tb_log_name,
                                            reset_num_timesteps)
        env = self.get_env()
        if isinstance(env, EpisodeStarts):  # callbacks see the env as it was given (SB3's
            self.env = env.venv             # EvalCallback compares its type with eval_env's)
        try:
            callback.init_callback(self)
        finally:
            self.env = env
        total = self.num_timesteps + total_steps if not reset_num_timesteps else total_steps
        total_timesteps = total  # what SB3's callbacks read: the step count to reach
        callback.on_training_start(locals(), globals())
        with torch.random.fork_rng(devices=[]), _progress(progress_bar, total_steps) as bar:
            torch.set_rng_state(self._torch_rng)
            started, last = time.perf_counter(), self.num_timesteps
            while self.num_timesteps < total:
                metrics = self.train_step(data, train_prefs)
                self.num_timesteps += 1
                _check_diverged(metrics, self.num_timesteps)
                for key, value in metrics.items():
                    if not math.isnan(value):  # pref_accuracy of a batch of ties only
                        self.logger.record_mean(f"train/{key}", value)
                bar(metrics)
                if log_interval > 0 and self.num_timesteps % log_interval == 0:
                    elapsed = time.perf_counter() - started
                    self._record_progress(val_prefs, data, (self.num_timesteps - last) / elapsed)
                    started, last = time.perf_counter(), self.num_timesteps
                if not callback.on_step():
                    break
            self._torch_rng = torch.get_rng_state()
        callback.on_training_end()
        return self

    def _check_data(self, data: TrajectoryDataset, prefs: PreferenceSet) -> None:
        self._check_dataset(data)
        prefs.validate(data)
        prefs.require_preferences()
        longest_segment = int(prefs["length"].max())
        if longest_segment > self.config.max_segment_len:
            raise OPPOError(f"preference segments of {longest_segment} steps exceed "
                            f"max_segment_len={self.config.max_segment_len}; raise it")

    def _check_dataset(self, data: TrajectoryDataset,
                       fix: str = "build the model from the dataset's spaces") -> None:
        if data.obs_dim != self.observation_space.shape[0] \
                or data.act_dim != self.action_space.shape[0]:
            raise OPPOError(f"the dataset has observations of size {data.obs_dim} and actions "
                            f"of size {data.act_dim}, the model "
                            f"{self.observation_space.shape[0]} and {self.action_space.shape[0]}"
                            f"; {fix}")
        space = data.action_space
        if isinstance(space, gym.spaces.Box) and not (
                np.allclose(space.low, self.action_space.low)
                and np.allclose(space.high, self.action_space.high)):
            raise OPPOError(f"the dataset's action bounds differ from the model's action space; "
                            f"{fix}")
        longest = int(data.lengths.max())
        if longest > self.config.max_timestep:
            raise OPPOError(f"the dataset has an episode of {longest} steps but max_timestep is "
                            f"{self.config.max_timestep}; raise config.max_timestep")

    def train_step(self, data: TrajectoryDataset, prefs: PreferenceSet) -> dict[str, float]:
        """One iteration of Algorithm 1 on a sampled window batch and preference batch."""
        cfg = self.config
        _set_training(self.encoder, True)
        _set_training(self.policy, True)
        lr = cfg.learning_rate * min(1.0, (self.num_timesteps + 1) / max(cfg.warmup_steps, 1))
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        if not cfg.encoder_warmup:  # [encoder, policy]: the encoder at full rate from step 1
            self.optimizer.param_groups[0]["lr"] = cfg.learning_rate

        window = self._to_torch(data.sample_windows(self._rng, cfg.batch_size, cfg.context_len))
        rows = self._rng.integers(0, len(prefs), size=cfg.pref_batch_size)
        seg_i, seg_j = self._pair_segments(data, prefs, rows)
        y = torch.as_tensor(prefs["y"][rows], dtype=torch.float32, device=self.device)

        # Step 1: encoder and policy.
        with autocast(self.device, self.precision):
            z, z_i, z_j = self._encode_together(window, seg_i, seg_j)
            predicted = self.policy(window.states, window.actions, z, window.timesteps,
                                    window.attention_mask)
        loss_him = him_loss(predicted, window.actions, window.mask)
        z_pos, z_neg, weight = order_pairs(z_i, z_j, y)
        loss_pm = preference_loss(self.z_star.detach(), z_pos, z_neg, weight, cfg.margin)
        loss_norm = norm_loss(torch.cat([z, z_i, z_j]))
        loss = loss_him + cfg.alpha * loss_pm + cfg.beta * loss_norm
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        # Each network's norm once; clipped with its own, or with the norm over both.
        utils = torch.nn.utils
        nets = [list(net.parameters()) for net in (self.encoder, self.policy)]
        encoder_norm, policy_norm = (
            utils.get_total_norm([p.grad for p in ps if p.grad is not None]) for ps in nets)
        if cfg.clip_per_network:
            for params, norm in zip(nets, (encoder_norm, policy_norm), strict=True):
                utils.clip_grads_with_norm_(params, cfg.grad_clip, norm)
        else:
            utils.clip_grads_with_norm_([*nets[0], *nets[1]], cfg.grad_clip,
                                        torch.linalg.vector_norm(
                                            torch.stack([encoder_norm, policy_norm])))
        self.optimizer.step()

        # Step 2: z*, on the same embeddings with the encoder held fixed.
        loss_z = preference_loss(self.z_star, z_pos.detach(), z_neg.detach(), weight, cfg.margin)
        self.z_optimizer.zero_grad(set_to_none=True)
        loss_z.backward()
        self.z_optimizer.step()

        with torch.no_grad():
            accuracy = _preference_accuracy(self.z_star, z_pos, z_neg, weight)
            # One device-to-host copy for every figure (one sync per step on a GPU).
            values = torch.stack([loss_him, loss_pm, loss_norm, loss_z, loss, encoder_norm,
                                  policy_norm, accuracy]).float().tolist()
        metrics = dict(zip(("him_loss", "pm_loss", "norm_loss", "z_star_loss", "loss",
                            "encoder_grad_norm", "policy_grad_norm", "pref_accuracy"), values,
                           strict=True))
        return {**metrics, "learning_rate": lr,
                "z_star_learning_rate": self.z_optimizer.param_groups[0]["lr"]}

    def _encode_together(self, window: TensorBatch, seg_i: TensorBatch, seg_j: TensorBatch
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Embeddings of the HIM windows and both sides of the pairs; one encoder call when
        their widths agree."""
        parts = (window, seg_i, seg_j)
        if len({p.states.shape[1] for p in parts}) == 1:
            states, actions, timesteps, mask = (
                torch.cat([getattr(p, name) for p in parts])
                for name in ("states", "actions", "timesteps", "mask"))
            joined = TensorBatch(states, actions, timesteps, mask,
                                 padded=any(p.padded for p in parts))
            z_all = self.encoder(joined.states, joined.actions, joined.timesteps,
                                 joined.attention_mask)
            sizes = [p.states.shape[0] for p in parts]
            z, z_i, z_j = torch.split(z_all, sizes)
            return z, z_i, z_j
        z, z_i, z_j = (self.encoder(p.states, p.actions, p.timesteps, p.attention_mask)
                       for p in parts)
        return z, z_i, z_j

    def _pair_segments(self, data: TrajectoryDataset, prefs: PreferenceSet,
                       rows: np.ndarray) -> tuple[TensorBatch, TensorBatch]:
        seg_i, seg_j = prefs.segments(data, rows)
        return self._to_torch(seg_i), self._to_torch(seg_j)

    def split_preferences(self, prefs: PreferenceSet) -> tuple[PreferenceSet,
                                                                 PreferenceSet | None]:
        """(trained on, held out): the split :meth:`learn` makes of ``prefs`` (the ``split``
        column, else a ``pref_val_fraction`` seeded by the model's seed)."""
        return prefs.train_val_split(self.config.pref_val_fraction, self.seed)

    def _embedded_pairs(self, data: TrajectoryDataset, prefs: PreferenceSet, rows: np.ndarray
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(z+, z-, weight) of the labelled pairs ``rows``, encoded with dropout off."""
        seg_i, seg_j = self._pair_segments(data, prefs, rows)
        y = torch.as_tensor(prefs["y"][rows], dtype=torch.float32, device=self.device)
        return order_pairs(self._encode_batch(seg_i), self._encode_batch(seg_j), y)

    def _record_progress(self, val_prefs: PreferenceSet | None, data: TrajectoryDataset,
                         steps_per_second: float) -> None:
        if val_prefs is not None:
            # Ties order nothing: scored are the first decided pairs; nothing without one.
            rows = np.flatnonzero(val_prefs.decided)[:HELD_OUT_EVAL_PAIRS]
            if rows.size:
                z_pos, z_neg, weight = self._embedded_pairs(data, val_prefs, rows)
                self.logger.record("eval/pref_accuracy_heldout", float(
                    _preference_accuracy(self.z_star.detach(), z_pos, z_neg, weight)))
        self.logger.record("train/precision", self.precision, exclude="tensorboard")
        self.logger.record("time/iterations_per_second", steps_per_second)
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)

    # ------------------------------------------------------------------------------ contexts
    def _to_torch(self, batch: Batch) -> TensorBatch:
        """Normalise states and move a numpy batch to the model's device."""
        padded = not batch.mask.all()
        states = batch.states - self.state_mean
        states /= self.state_std
        if padded:
            states[~batch.mask] = 0.0
        timesteps = np.minimum(batch.timesteps, self.config.max_timestep - 1)
        return TensorBatch(self._tensor(states, np.float32),
                           self._tensor(batch.actions, np.float32),
                           self._tensor(timesteps, np.int64), self._tensor(batch.mask, np.bool_),
                           padded=bool(padded))

    def _tensor(self, array: np.ndarray, dtype: type) -> torch.Tensor:
        """``array`` on the device; on a CPU without a copy where it already has the dtype
        (``torch.as_tensor`` costs about 20 us a call at acting's sizes, this about 5)."""
        array = np.ascontiguousarray(array, dtype=dtype)
        if not array.flags.writeable:  # torch would warn about sharing it
            array = array.copy()
        tensor = torch.from_numpy(array)
        return tensor if self.device.type == "cpu" else tensor.to(self.device)

    @torch.no_grad()
    def _encode_batch(self, batch: TensorBatch, chunk: int = 256) -> torch.Tensor:
        _set_training(self.encoder, False)
        with autocast(self.device, self.precision):
            parts = [self.encoder(p.states, p.actions, p.timesteps, p.attention_mask)
                     for p in (batch.rows(slice(k, k + chunk))
                               for k in range(0, batch.states.shape[0], chunk))]
        return torch.cat(parts)

    def encode(self, segments: Batch) -> np.ndarray:
        """Embeddings z (B, Z) of raw (unnormalised) dataset segments, e.g. from
        ``TrajectoryDataset.gather``."""
        if not isinstance(segments, Batch):
            raise OPPOError(f"segments must be a Batch (e.g. from TrajectoryDataset.gather), "
                            f"got {type(segments).__name__}")
        states = np.asarray(segments.states, dtype=np.float32)
        if states.ndim != 3 or states.shape[-1] != self.observation_space.shape[0]:
            raise OPPOError(f"segments must have states of shape (B, T, "
                            f"{self.observation_space.shape[0]}), got {states.shape}")
        if states.shape[1] > self.config.max_segment_len:
            raise OPPOError(f"segments of {states.shape[1]} steps exceed max_segment_len="
                            f"{self.config.max_segment_len}")
        return self._encode_batch(self._to_torch(segments)).cpu().numpy()

    def encode_episodes(self, dataset: Any, positions: Any) -> np.ndarray:
        """Embeddings z (n, Z) of whole episodes of ``dataset`` (positional indices), each
        read by the encoder in one pass however long it is (``max_segment_len`` bounds
        training segments, not this): the paper's z of a trajectory."""
        data = as_trajectory_dataset(dataset)
        self._check_dataset(data)
        out = []
        for position in np.asarray(positions, dtype=np.int64).reshape(-1):
            if not 0 <= position < data.num_episodes:
                raise OPPOError(f"episode position {position} is not in the dataset's "
                                f"{data.num_episodes} episodes")
            episode = data.gather(np.array([position]), np.array([0]),
                                  data.lengths[[position]])
            out.append(self._encode_batch(self._to_torch(episode)).cpu().numpy()[0])
        return np.stack(out) if out else np.zeros((0, self.config.z_dim), np.float32)

    @property
    def context(self) -> np.ndarray:
        """The context the policy is deployed with: z* unless :meth:`set_context` chose another."""
        value = self.z_star if self._context is None else self._context
        return value.detach().cpu().numpy().copy()

    def set_context(self, z: np.ndarray | None) -> None:
        """Deploy the policy with context ``z`` (Z,) instead of z*; ``None`` restores z*."""
        self._context = None if z is None else self._check_context(z)

    @contextmanager
    def using_context(self, z: np.ndarray | None) -> Iterator[OPPO]:
        """``with model.using_context(z_low): evaluate_policy(model, env)``."""
        previous = self._context
        self.set_context(z)
        try:
            yield self
        finally:
            self._context = previous

    def _check_context(self, z: Any) -> torch.Tensor:
        try:
            value = np.asarray(z, dtype=np.float32)
        except (TypeError, ValueError):
            raise OPPOError(f"a context must be {self.config.z_dim} finite numbers, got "
                            f"{type(z).__name__}") from None
        if value.shape != (self.config.z_dim,) or not np.isfinite(value).all():
            raise OPPOError(f"a context must be {self.config.z_dim} finite numbers, got shape "
                            f"{value.shape}")
        return torch.as_tensor(value, device=self.device)

    # ------------------------------------------------------------------------------ predict
    def predict(self, observation: Any, state: tuple[np.ndarray, ...] | None = None,
                episode_start: Any = None, deterministic: bool = True,
                context: np.ndarray | None = None) -> tuple[np.ndarray, tuple[np.ndarray, ...]
                                                            | None]:
        """Action for one observation (S,) or a VecEnv batch (N, S), as SB3's ``predict``;
        with a structured ``env_observation_space``, one observation or a batch of it (a dict
        of (N, ...) arrays for a Dict space) as the env or VecEnv returns it.

        The policy acts on the last K steps. With ``state`` (arrays: observations, actions,
        timesteps, lengths, as returned by the previous call) that history is the caller's
        and the model keeps nothing. With ``state=None`` the model continues its own history
        of the batch it last saw, so a plain ``action, _ = model.predict(obs)`` loop acts as
        the state path does; call :meth:`reset` (or pass ``episode_start=True``) at each
        ``env.reset()``, except on observations just returned by :meth:`get_env`'s env, which
        says itself which envs it reset (SB3's own loop). Either way, rows whose
        ``episode_start`` is set are cleared before the observation is added. The model's
        own history also starts afresh when the batch size changes and when a row reaches
        ``config.max_timestep`` steps (no episode is longer). Observations from
        ``HistoryWrapper`` carry their own history and return ``state=None``. The policy is
        deterministic, so ``deterministic`` changes nothing.
        """
        if isinstance(observation, Mapping) and (self.env_observation_space is None
                                                 or set(HISTORY_KEYS) <= set(observation)):
            return self._predict_history(observation, context), None
        obs_dim = self.observation_space.shape[0]
        if self.env_observation_space is not None:
            obs, single = flatten(self.env_observation_space, observation)
        else:
            try:
                obs = np.asarray(observation, dtype=np.float32)
            except (TypeError, ValueError):
                raise OPPOError(f"observation must be numbers of shape ({obs_dim},) or "
                                f"(n_envs, {obs_dim}), got {type(observation).__name__}"
                                ) from None
            single = obs.ndim == 1
            if obs.shape[-1:] != (obs_dim,) or obs.ndim not in (1, 2) or obs.size == 0:
                raise OPPOError(f"observation has shape {obs.shape}; expected ({obs_dim},) or "
                                f"(n_envs, {obs_dim})")
        if not np.isfinite(obs).all():  # before any history changes
            raise OPPOError("observation contains NaN or inf")
        obs = obs.reshape(-1, obs_dim)
        starts = _episode_starts(episode_start, len(obs))
        if state is None:
            before = None if self._history is None else self._history.copy()
            buffer = self._own_history(len(obs))
            starts |= buffer.lengths >= self.config.max_timestep
            noted = self.env.starts_of(observation) if isinstance(self.env, EpisodeStarts) \
                else None
            if episode_start is None and noted is not None:
                starts |= noted
        else:
            self._disown(state)
            buffer = ContextBuffer.from_state(state)
            if buffer.observations.shape != (len(obs), self.config.context_len, obs_dim) \
                    or buffer.actions.shape[2:] != self.action_space.shape:
                raise OPPOError(f"state holds {buffer.observations.shape[0]} envs of "
                                f"{buffer.observations.shape[1]} steps but the model expects "
                                f"{len(obs)} envs of {self.config.context_len} steps of its "
                                "own sizes; pass state=None, episode_start=True to start afresh")
        buffer.clear(starts)
        buffer.push(obs)
        actions = self._act(buffer, context, checked=state is None)
        buffer.record(actions)
        out_state = buffer.as_state()
        if state is None:  # the caller's copy never aliases the model's own history
            out_state = tuple(a.copy() for a in out_state)
            self._pending = [*self._pending[1 - PENDING_CALLS:], (out_state, before)]
        return (actions[0] if single else actions), out_state

    def _disown(self, state: tuple[np.ndarray, ...]) -> None:
        """A recent stateless call's state came back: that call began the caller's own loop,
        so its step is taken out of the model's history (and out of what later calls kept)."""
        for k, (handed, before) in enumerate(self._pending):
            if handed is state:
                if k == len(self._pending) - 1:
                    self._history = before
                else:
                    self._pending[k + 1] = (self._pending[k + 1][0], before)
                del self._pending[k]
                return

    def reset(self) -> None:
        """Forget the history of stateless :meth:`predict` calls: call it at ``env.reset()``
        when acting with ``action, _ = model.predict(obs)``."""
        self._history = None
        self._pending = []

    def _own_history(self, n_envs: int) -> ContextBuffer:
        history = self._history
        if history is None or len(history.lengths) != n_envs:
            history = self._history = ContextBuffer.empty(
                n_envs, self.config.context_len, self.observation_space.shape[0],
                self.action_space.shape[0])
        return history

    def _predict_history(self, observation: Mapping[str, Any], context: Any) -> np.ndarray:
        buffer, single = ContextBuffer.from_observation(
            observation, self.config.context_len, self.observation_space.shape[0],
            self.action_space.shape[0])
        actions = self._act(buffer, context)
        return actions[0] if single else actions

    @torch.inference_mode()
    def _act(self, history: ContextBuffer, context: Any, checked: bool = False) -> np.ndarray:
        """The newest step's action for every row of ``history`` (both predict paths);
        ``checked``: the model's own history, whose every observation was checked on entry
        and whose actions and timesteps it wrote itself, so it is not checked again."""
        observations, actions, timesteps = history.observations, history.actions, \
            history.timesteps
        if not checked:
            if not (np.isfinite(observations).all() and np.isfinite(actions).all()):
                raise OPPOError("the history (a caller's state or HistoryWrapper dict) contains "
                                "NaN or inf")
            if timesteps.min(initial=0) < 0:  # above max_timestep: its last embedding
                raise OPPOError("history timesteps must be >= 0; pass the state predict "
                                "returned, or episode_start=True to start afresh")
        _set_training(self.policy, False)
        batch = self._to_torch(Batch(observations, actions, timesteps, history.mask))
        if context is not None:
            z = self._check_context(context)
        else:
            z = self.z_star if self._context is None else self._context
        z = z.expand(batch.states.shape[0], -1)
        precision = self.precision
        if self._auto_precision:  # small batches act faster in fp32 on a CPU
            precision = acting_precision(precision, self.device, batch.states.shape[0],
                                         3 * self.config.context_len - 1,
                                         self.config.embed_dim)
        with autocast(self.device, precision):
            predicted = self._acting_policy(batch.states, batch.actions, z, batch.timesteps,
                                            batch.attention_mask)
        return predicted.cpu().numpy()

    def _acting_policy(self, states: torch.Tensor, actions: torch.Tensor, z: torch.Tensor,
                       timesteps: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """The newest step's actions (B, A): the policy's :meth:`~ContextPolicy.act`, its
        arithmetic compiled when ``compile=True`` (weights stay graph inputs, so training
        between calls is followed)."""
        if self.compile and self._compiled_policy is None:
            self._compiled_policy = torch.compile(acting_forward, dynamic=False)
        try:
            return self.policy.act(states, actions, z, timesteps, mask,
                                   self._compiled_policy if self.compile else None)
        except Exception as exc:
            from torch._dynamo.exc import BackendCompilerFailed
            from torch._inductor.exc import InductorError

            if not isinstance(exc, BackendCompilerFailed | InductorError):
                raise
            # The compiler's own message is pages long: one line instead.
            first = (str(exc).strip().splitlines() or [""])[0][:160]
            raise OPPOError(f"compile=True failed here ({type(exc).__name__}: {first}); "
                            "install a C++ compiler (g++) or use compile=False") from None

    # ---------------------------------------------------------------------------- model files
    def save(self, path: ModelTarget) -> Path | None:
        """Write the model to a zip (``.zip`` added when the path has no suffix; returns the
        path), or into an open binary file object such as ``io.BytesIO`` (returns None)."""
        data = {"oppo_sb_version": __version__, "system_info": system_info(self.device),
                **dump_fields(self, FILE_FIELDS)}
        weights = {**{f"encoder.{k}": v for k, v in self.encoder.state_dict().items()},
                   **{f"policy.{k}": v for k, v in self.policy.state_dict().items()},
                   "z_star": self.z_star.data}
        optimizer = {"torch_rng": self._torch_rng,
                     **_optimizer_tensors("encoder_policy", self.optimizer),
                     **_optimizer_tensors("z_star", self.z_optimizer)}
        return write_model(path, data, weights, optimizer)

    @classmethod
    def load(cls, path: ModelTarget, env: Any = None, device: str = "auto",
             custom_objects: dict[str, Any] | None = None, print_system_info: bool = False,
             force_reset: bool = True, *, precision: str = "auto", **kwargs: Any) -> OPPO:
        """Read a model written by :meth:`save`, from a path or an open binary file object
        (no pickle is involved). ``device`` and ``precision`` are chosen for this machine,
        whatever the model was trained with; ``kwargs`` replace config fields (as SB3's
        ``load`` changes hyperparameters).

        SB3's other keywords mean what they mean there: ``custom_objects`` maps fields of the
        file's ``data`` (``observation_space``, ``action_space``, ``config``, ...) to values
        used instead of the stored ones (names the file lacks are ignored, as SB3 ignores
        them); ``print_system_info`` prints the versions and hardware the file was saved with
        beside this machine's. ``force_reset`` changes nothing: ``learn`` never steps an env,
        so there is no episode to reset."""
        show = partial(_print_system_info, device=resolve_device(device)) \
            if print_system_info else None
        values, weights, optimizer, source = read_declared(path, FILE_FIELDS, on_data=show)
        custom = custom_objects or {}
        replaced = sorted(k for k in custom if k in values)
        values.update({k: custom[k] for k in replaced})
        structured = values["env_observation_space"]
        if structured is not None and (is_flat(structured) or flat_box(structured).shape
                                       != values["observation_space"].shape):
            raise OPPOError(f"{source}: field env_observation_space does not flatten to "
                            "observation_space; the file is damaged or was not written by "
                            "oppo-sb")
        model = cls(structured or values["observation_space"], values["action_space"],
                    values["config"],
                    seed=values["seed"], device=device, precision=precision, **kwargs)
        try:
            model._set_parameters(model._file_parameters(values, weights, optimizer), True)
            apply_fields(model, values, FILE_FIELDS, skip=CONSTRUCTOR_FIELDS)
            torch_rng = optimizer["torch_rng"]
            if torch_rng.dtype != torch.uint8 or torch_rng.shape != model._torch_rng.shape:
                raise ValueError("torch_rng is not a torch generator state")
            model._torch_rng = torch_rng
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            cause = f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"
            if replaced:
                raise OPPOError(f"{source}: its weights do not fit the model that "
                                f"custom_objects ({', '.join(replaced)}) describes ({cause}); "
                                "change hyperparameters with OPPO.load(path, field=value) "
                                "instead") from None
            raise OPPOError(f"{source} does not match this oppo-sb's model layout "
                            f"({cause})") from None
        if env is not None:
            model.set_env(env)
        return model

    def get_parameters(self) -> dict[str, dict[str, Any]]:
        """The learned state by object, as SB3's ``get_parameters``: the ``encoder`` and
        ``policy`` state dicts, ``z_star`` (``{"z_star": tensor}``), ``state_stats`` (the
        normalisation the networks read their inputs under: ``state_mean``, ``state_std``)
        and the optimizers' state dicts (``optimizer``, ``z_star.optimizer``)."""
        return {"encoder": self.encoder.state_dict(), "policy": self.policy.state_dict(),
                "z_star": {"z_star": self.z_star.detach().clone()},
                "state_stats": {"state_mean": torch.from_numpy(self.state_mean.copy()),
                                "state_std": torch.from_numpy(self.state_std.copy())},
                "optimizer": self.optimizer.state_dict(),
                "z_star.optimizer": self.z_optimizer.state_dict()}

    def set_parameters(self, load_path_or_dict: ModelTarget | dict[str, Any],
                       exact_match: bool = True) -> None:
        """Load what :meth:`get_parameters` returned, or those objects from a model file
        (its config, counters and spaces stay this model's), as SB3's ``set_parameters``.
        With ``exact_match`` every object must be given; shapes must be this model's."""
        source: Any = "the parameters"
        if isinstance(load_path_or_dict, dict):
            params = load_path_or_dict
        else:
            values, weights, optimizer, source = read_declared(load_path_or_dict, FILE_FIELDS)
            params = self._file_parameters(values, weights, optimizer)
        try:
            self._set_parameters(params, exact_match)
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise OPPOError(f"{source} do not fit this model ({type(exc).__name__}: "
                            f"{str(exc).splitlines()[0][:120]}); give a model's "
                            "get_parameters() of the same config and spaces") from None

    def _file_parameters(self, values: dict[str, Any], weights: dict[str, torch.Tensor],
                         optimizer: dict[str, torch.Tensor]) -> dict[str, Any]:
        """A model file's weights and optimizer state as :meth:`get_parameters` gives them."""
        return {"encoder": _strip("encoder.", weights), "policy": _strip("policy.", weights),
                "z_star": {"z_star": weights["z_star"]},
                "state_stats": {"state_mean": torch.as_tensor(values["state_mean"]),
                                "state_std": torch.as_tensor(values["state_std"])},
                "optimizer": _optimizer_state("encoder_policy", self.optimizer, optimizer),
                "z_star.optimizer": _optimizer_state("z_star", self.z_optimizer, optimizer)}

    def _set_parameters(self, params: dict[str, Any], exact_match: bool) -> None:
        unknown = sorted(set(params) - set(PARAMETER_OBJECTS))
        missing = [k for k in PARAMETER_OBJECTS if k not in params] if exact_match else []
        if unknown or missing:
            raise ValueError(f"unknown objects {unknown}, missing {missing} (objects: "
                             f"{', '.join(PARAMETER_OBJECTS)})")
        if "encoder" in params:
            self.encoder.load_state_dict(params["encoder"])
        if "policy" in params:
            self.policy.load_state_dict(params["policy"])
        if "z_star" in params:
            self.z_star.data.copy_(torch.as_tensor(params["z_star"]["z_star"]))
        if "state_stats" in params:
            size = self.observation_space.shape
            mean, std = (np.asarray(torch.as_tensor(params["state_stats"][k]).cpu(), np.float32)
                         for k in ("state_mean", "state_std"))
            if mean.shape != size or std.shape != size or not np.isfinite(mean).all() \
                    or not (std > 0).all() or not np.isfinite(std).all():
                raise ValueError(f"state_stats must be finite arrays of shape {size}, std > 0")
            self.state_mean, self.state_std, self._stats_fitted = mean, std, True
        for name, optimizer in (("optimizer", self.optimizer),
                                ("z_star.optimizer", self.z_optimizer)):
            if params.get(name) is not None:
                optimizer.load_state_dict(params[name])
        self.policy.weights_changed()


def _print_system_info(data: dict[str, Any], device: torch.device) -> None:
    saved = data.get("system_info")
    here = system_info(device)
    print("== CURRENT SYSTEM INFO ==")
    for key, value in here.items():
        print(f"- {key}: {value}")
    print("== SAVED MODEL SYSTEM INFO ==")
    if not isinstance(saved, dict):
        print("- not recorded in this file")
        return
    for key, value in saved.items():
        print(f"- {str(key)[:40]}: {str(value)[:200]}")


DIVERGENCE_FIGURES = ("him_loss", "pm_loss", "norm_loss", "z_star_loss", "encoder_grad_norm",
                      "policy_grad_norm")


def _check_diverged(metrics: dict[str, float], step: int) -> None:
    """Stop at the first step whose losses or gradients are not finite (the weights are no
    longer usable), naming the figure: never a model that silently acts NaN."""
    for name in DIVERGENCE_FIGURES:
        if not math.isfinite(metrics[name]):
            raise OPPOError(f"training diverged at step {step}: {name} is {metrics[name]}; "
                            "lower learning_rate or z_star_lr, check the dataset's scale, and "
                            "restart from an earlier checkpoint")


def _preference_accuracy(z_star: torch.Tensor, z_pos: torch.Tensor, z_neg: torch.Tensor,
                         weight: torch.Tensor) -> torch.Tensor:
    """Share of non-tie pairs whose preferred segment is nearer to z*: a 0-d tensor, NaN when
    every pair ties (no device sync, so a training step reads it back with its losses)."""
    decided = weight > 0
    nearer = (z_pos - z_star).norm(dim=-1) < (z_neg - z_star).norm(dim=-1)
    return (nearer & decided).sum() / decided.sum()


def _set_training(module: torch.nn.Module, training: bool) -> None:
    if module.training != training:  # Module.train walks every submodule: not per call
        module.train(training)


def _episode_starts(episode_start: Any, n_envs: int) -> np.ndarray:
    """``predict``'s ``episode_start`` as (N,) bool: None, one flag for all envs, or one per env."""
    if episode_start is None:
        return np.zeros(n_envs, dtype=bool)
    try:
        raw = np.asarray(episode_start)
        flags = raw.dtype.kind in "biuf" and not (raw.dtype.kind == "f" and np.isnan(raw).any())
    except (TypeError, ValueError):  # a ragged list
        flags = False
    if not flags:
        raise OPPOError(f"episode_start must be flags (bools or 0/1 numbers, as SB3 passes "
                        f"dones), one per env or one for all; got {episode_start!r:.60}")
    starts = raw.astype(bool).reshape(-1)
    if starts.size == 1:
        return np.full(n_envs, bool(starts[0]))
    if starts.size != n_envs:
        raise OPPOError(f"episode_start has {starts.size} entries for a batch of {n_envs} "
                        "observations; give one flag per env")
    return starts.copy()


def _optimizer_tensors(prefix: str, optimizer: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    out = {}
    for index, state in optimizer.state_dict()["state"].items():
        for key, value in state.items():
            out[f"{prefix}.{index}.{key}"] = torch.as_tensor(value)
    return out


def _optimizer_state(prefix: str, optimizer: torch.optim.Optimizer,
                     tensors: dict[str, torch.Tensor]) -> dict[str, Any] | None:
    """The state dict a model file's ``prefix`` tensors give ``optimizer`` (None: no state,
    as before the first step)."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, value in tensors.items():
        head, _, rest = name.partition(".")
        if head != prefix:
            continue
        index, _, key = rest.partition(".")
        state.setdefault(int(index), {})[key] = value
    return {"state": state, "param_groups": optimizer.state_dict()["param_groups"]} \
        if state else None


def _strip(prefix: str, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}


def _check_seed(seed: Any) -> None:
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)
                             or not 0 <= seed < 2**32):
        raise OPPOError(f"seed must be an integer in [0, 2**32), got {seed!r}")


def make_env(env_id: str) -> gym.Env[Any, Any]:
    """``gymnasium.make(env_id)``, failing in one line that says what to install."""
    try:
        return gym.make(env_id)
    except gym.error.Error as exc:
        raise OPPOError(f"environment {env_id!r} is not available ({exc}); install "
                        "gymnasium[mujoco] or register the env") from None
    except ImportError as exc:
        raise OPPOError(f"environment {env_id!r} needs a missing package ({exc.name}); "
                        "install gymnasium[mujoco]") from None


def _as_vec_env(env: Any) -> VecEnv:
    if isinstance(env, str) and env.endswith("Policy"):  # SB3's PPO("MlpPolicy", env)
        raise OPPOError(f"OPPO takes no policy name ({env!r}; its policy is its context "
                        "transformer): give the env first, OPPO(env), or "
                        "OPPO(observation_space, action_space)")
    if isinstance(env, str):  # an env id, as SB3 takes it
        env = make_env(env)
    if isinstance(env, gym.Env):
        env = DummyVecEnv([lambda: env])
    if not isinstance(env, VecEnv):
        raise OPPOError(f"expected a gymnasium Env or env id, a VecEnv or a Space, got "
                        f"{type(env).__name__}")
    _check_raw_observations(env, "the env")
    return env if isinstance(env, EpisodeStarts) else EpisodeStarts(env)


class EpisodeStarts(VecEnvWrapper):
    """The model's env as :meth:`OPPO.get_env` hands it out: it notes which envs begin an
    episode with the observations it returns (all of them at ``reset``, the finished ones
    after a step, which a VecEnv resets itself), so that ``predict`` on those very
    observations, with no ``episode_start``, clears those envs' histories as SB3's recurrent
    policies clear theirs on ``episode_start=dones``. Anything else is the wrapped env's."""

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self._observations: Any = None
        self._starts: np.ndarray | None = None

    def reset(self) -> VecEnvObs:
        observations = self.venv.reset()
        self._note(observations, np.ones(self.num_envs, dtype=bool))
        return observations

    def step_wait(self) -> VecEnvStepReturn:
        observations, rewards, dones, infos = self.venv.step_wait()
        self._note(observations, np.asarray(dones, dtype=bool).reshape(-1))
        return observations, rewards, dones, infos

    def _note(self, observations: Any, starts: np.ndarray) -> None:
        self._observations, self._starts = observations, starts.copy()

    def starts_of(self, observations: Any) -> np.ndarray | None:
        """Which envs begin an episode with ``observations``, once, if they are the very
        object this env returned last (a copy or another env's are not taken for them)."""
        if self._starts is None or observations is not self._observations:
            return None
        starts, self._starts = self._starts, None
        return starts


def _check_raw_observations(env: VecEnv, what: str) -> None:
    """Refuse an env that normalises its observations: the model scales them itself, with
    its dataset's statistics, so a normalising wrapper would scale them twice."""
    vec_normalize = unwrap_vec_normalize(env)
    if (vec_normalize is not None and vec_normalize.norm_obs) \
            or any(env.env_is_wrapped(gym.wrappers.NormalizeObservation)):
        raise OPPOError(f"{what} normalises observations, which OPPO does itself with its "
                        "dataset's statistics; give it without VecNormalize (or with "
                        "norm_obs=False) and without NormalizeObservation")


def _as_callback(callback: Any) -> BaseCallback:
    if callback is None:
        return CallbackList([])
    if isinstance(callback, list):
        return CallbackList(callback)
    if isinstance(callback, BaseCallback):
        return callback
    if callable(callback):
        return ConvertCallback(callback)
    raise OPPOError(f"callback must be a BaseCallback, a list of them or a function, got "
                    f"{type(callback).__name__}")


def _offline_callback(callback: BaseCallback) -> tuple[BaseCallback, bool]:
    """The callback without SB3's ProgressBarCallback (which counts env steps; whether one
    was given comes back, for OPPO's own bar in gradient steps), refusing callbacks that
    count env episodes, which offline training has none of."""
    if isinstance(callback, StopTrainingOnMaxEpisodes):
        raise OPPOError("StopTrainingOnMaxEpisodes counts env episodes, and offline training "
                        "runs none; stop after gradient steps with total_steps, or on "
                        "evaluations with EvalCallback(callback_after_eval=...)")
    if isinstance(callback, ProgressBarCallback):
        return CallbackList([]), True
    if isinstance(callback, EvalCallback):
        _check_raw_observations(callback.eval_env, "EvalCallback's eval_env")
    if isinstance(callback, CallbackList):
        kept = [_offline_callback(c) for c in callback.callbacks]
        return CallbackList([c for c, _ in kept]), any(bar for _, bar in kept)
    return callback, False


@contextmanager
def _progress(enabled: bool, total: int) -> Iterator[Any]:
    """A rich progress bar in gradient steps (SB3's own bar counts env steps)."""
    if not enabled:
        yield lambda metrics: None
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (TextColumn("[bold]OPPO"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[rate]:.1f} it/s"), TextColumn("{task.fields[info]}"),
               TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, refresh_per_second=4) as progress:
        task = progress.add_task("train", total=total, rate=0.0, info="")
        started = time.perf_counter()

        def update(metrics: dict[str, float]) -> None:
            done = progress.tasks[0].completed + 1
            rate = done / max(time.perf_counter() - started, 1e-9)
            info = f"him {metrics['him_loss']:.4f} pm {metrics['pm_loss']:.3f}"
            progress.update(task, advance=1, rate=rate, info=info)

        yield update


__all__ = ["OPPO", "him_loss", "norm_loss", "order_pairs", "preference_loss"]

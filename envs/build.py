"""Build D4RL-style datasets locally: train a behaviour policy with SB3, stop at "medium".

Recipe (D4RL's, Fu et al. 2020, on gymnasium's v5 MuJoCo tasks): a behaviour policy (SB3's
PPO with observation and reward normalisation by default, or SAC) is trained until the mean
return of its stochastic policy, the one whose rollouts are recorded, reaches
``medium_fraction`` of the way from D4RL's random to its expert score (1/3 by default). Then
- ``medium``: rollouts of that policy (stochastic actions), ``medium_steps`` steps;
- ``medium-replay``: every complete episode the agent played while training;
- ``random``: rollouts of uniformly random actions, ``random_steps`` steps;
- with ``expert_train_steps > 0``: training goes on for that many more steps, ``expert``
  records the resulting policy and ``medium-expert`` is medium followed by expert.
Datasets are written to the local Minari store as ``oppo-sb/<task>/<kind>-v0`` with D4RL's
reference scores, so normalised scores use the usual 0-100 scale. Checkpoints in
``workdir`` let an interrupted build resume where it stopped.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from oppo_sb.errors import OPPOError
from oppo_sb.minari_io import TASKS, Task, check_new_id, local_id, write_minari
from oppo_sb.oppo import make_env
from oppo_sb.save_util import atomic_bytes, read_json

ALGORITHMS = ("ppo", "sac")
RECORDING_ENVS = 32
"""Envs stepped together when recording medium / expert rollouts (batched predictions)."""


@dataclass(frozen=True)
class Budget:
    """How much to spend on a build (env steps unless stated)."""

    max_train_steps: int = 1_000_000
    """Give up if the behaviour policy is not "medium" after this many training steps."""
    eval_every: int = 10_000
    """Evaluate the behaviour policy this often."""
    eval_episodes: int = 5
    checkpoint_every: int = 50_000
    """Save the agent and its replay buffer this often (and when medium is reached)."""
    medium_fraction: float = 1 / 3
    """Stop when evaluation reaches random + fraction * (expert - random)."""
    medium_steps: int = 1_000_000
    random_steps: int = 100_000
    expert_train_steps: int = 0
    """Extra training after medium for the expert policy; 0 builds no expert data."""
    expert_steps: int = 1_000_000
    algorithm: str | None = None
    """The behaviour policy's SB3 algorithm, None for the task's ``behaviour``: ``ppo``
    (rollouts of 256 steps per env, minibatches of 64, observations and rewards normalised;
    on 2 CPU cores about 1000 env steps/s, hopper's medium return after about 110,000 steps)
    or ``sac`` (one update per env step, batches of 256; about 100 env steps/s here)."""
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden layers of the policy (and value / Q networks)."""
    n_envs: int = 8
    """Environments stepped together in training; the rollouts batch their predictions."""
    learning_starts: int = 5_000
    """SAC only: random actions before the first update."""

    def __post_init__(self) -> None:
        positive = ("max_train_steps", "eval_every", "eval_episodes", "checkpoint_every",
                    "n_envs")
        for f in fields(self):
            value = getattr(self, f.name)
            if str(f.type) == "int" and (isinstance(value, bool) or not isinstance(value, int)
                                         or value < (f.name in positive)):
                least = 1 if f.name in positive else 0
                raise OPPOError(f"build budget {f.name} must be an integer >= {least}, got "
                                f"{value!r}")
        if not 0 < self.medium_fraction <= 1:
            raise OPPOError("build budget medium_fraction must be in (0, 1]")
        if not self.net_arch or any(n < 1 for n in self.net_arch):
            raise OPPOError(f"build budget net_arch must be positive layer sizes, got "
                            f"{self.net_arch}")


@dataclass
class BuildState:
    """What a checkpoint remembers besides the agent itself."""

    trained_steps: int = 0
    medium_reached: bool = False
    evaluations: list[tuple[int, float]] = field(default_factory=list)
    algorithm: str = "sac"
    """The learner that wrote the checkpoint."""
    checkpoint: str = ""
    """The workdir's sub-folder holding this state's agent and episodes ("" before the
    first checkpoint)."""


class EpisodeRecorder(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray]):
    """Keeps every complete episode the wrapped env plays (medium-replay's source).

    :param episodes: a list to append to (recorders of parallel envs can share one)
    """

    def __init__(self, env: gym.Env[np.ndarray, np.ndarray],
                 episodes: list[dict[str, np.ndarray]] | None = None) -> None:
        super().__init__(env)
        self.episodes: list[dict[str, np.ndarray]] = [] if episodes is None else episodes
        self._current: dict[str, list[Any]] = {}

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._current = {"observations": [obs], "actions": [], "rewards": [],
                         "terminations": []}
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        cur = self._current
        cur["observations"].append(obs)
        cur["actions"].append(np.asarray(action, np.float32))
        cur["rewards"].append(float(reward))
        cur["terminations"].append(bool(terminated))
        if terminated or truncated:
            self.episodes.append({k: np.asarray(v) for k, v in cur.items()})
        return obs, reward, terminated, truncated, info


def rollouts(env_id: str, act: Callable[[np.ndarray], np.ndarray], seed: int,
             steps: int = 0, episodes: int = 0, n_envs: int = 1
             ) -> list[dict[str, np.ndarray]]:
    """Complete episodes of ``n_envs`` envs stepped together, ``act`` mapping a batch of
    observations to a batch of actions. Episode k starts from ``reset(seed=seed + k)``; no
    episode starts once those finished total ``steps`` steps and those finished or under way
    number ``episodes``; the ones under way are played to the end (so short episodes are
    not favoured)."""
    recorded: list[dict[str, np.ndarray]] = []
    envs = [EpisodeRecorder(make_env(env_id), recorded) for _ in range(n_envs)]
    started, total = 0, 0
    obs: dict[int, np.ndarray] = {}
    for i, env in enumerate(envs):
        obs[i] = env.reset(seed=seed + started)[0]
        started += 1
    while obs:
        active = sorted(obs)
        actions = act(np.stack([obs[i] for i in active]))
        for i, action in zip(active, actions, strict=True):
            next_obs, _, terminated, truncated, _ = envs[i].step(action)
            if not (terminated or truncated):
                obs[i] = next_obs
                continue
            total += len(recorded[-1]["actions"])
            under_way = len(obs) - 1
            if total < steps or len(recorded) + under_way < episodes:
                obs[i] = envs[i].reset(seed=seed + started)[0]
                started += 1
            else:
                del obs[i]
    for env in envs:
        env.close()
    return recorded


def _save_episodes(path: Path, episodes: Sequence[dict[str, np.ndarray]]) -> None:
    lengths = np.array([len(e["actions"]) for e in episodes], dtype=np.int64)
    arrays: dict[str, Any] = {
        k: np.concatenate([e[k] for e in episodes]) if episodes else np.zeros(0)
        for k in ("observations", "actions", "rewards", "terminations")}
    np.savez(path, lengths=lengths, **arrays)


def _load_episodes(path: Path) -> list[dict[str, np.ndarray]]:
    if not path.exists():
        return []
    with np.load(path, allow_pickle=False) as data:
        lengths = data["lengths"]
        out, a, o = [], 0, 0
        for n in lengths:
            out.append({"observations": data["observations"][o:o + n + 1],
                        "actions": data["actions"][a:a + n], "rewards": data["rewards"][a:a + n],
                        "terminations": data["terminations"][a:a + n]})
            a, o = a + n, o + n + 1
        return out


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """The behaviour policy's small nets run no faster on two threads, and the second one
    spins on a core that other work could use."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class Builder:
    """Trains the behaviour policy and writes the datasets of one task.

    :param task: a key of ``oppo_sb.minari_io.TASKS`` or a :class:`Task`
    :param budget: step budgets and SAC sizes
    :param seed: seeds SAC, the environments and the rollouts
    :param workdir: checkpoint folder (default ``~/.cache/oppo-sb/build/<task>-seed<seed>``)
    :param progress: called with (message) as the build proceeds
    """

    def __init__(self, task: str | Task, budget: Budget | None = None, seed: int = 0,
                 workdir: str | os.PathLike[str] | None = None,
                 progress: Callable[[str], None] | None = None) -> None:
        if isinstance(task, str):
            if task not in TASKS:
                raise OPPOError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}")
            task = TASKS[task]
        self.task = task
        self.budget = budget or Budget()
        self.algorithm = self.budget.algorithm or task.behaviour
        if self.algorithm not in ALGORITHMS:
            raise OPPOError(f"unknown behaviour algorithm {self.algorithm!r}; choose "
                            f"{' or '.join(ALGORITHMS)}")
        self.seed = seed
        default = Path("~/.cache/oppo-sb/build").expanduser() / f"{task.name}-seed{seed}"
        self.workdir = Path(workdir) if workdir is not None else default
        self.progress = progress or (lambda message: None)
        self.target = task.random_score + self.budget.medium_fraction * (
            task.expert_score - task.random_score)

    # ------------------------------------------------------------------ behaviour policy
    def _agent(self, venv: Any, files: Path) -> Any:
        """A new agent on ``venv`` (wrapped in ``VecNormalize`` for PPO), or the one
        checkpointed in ``files``."""
        from stable_baselines3 import PPO, SAC
        from stable_baselines3.common.vec_env import VecNormalize

        b = self.budget
        checkpoint = files / "behaviour.zip"
        if self.algorithm == "ppo":
            venv = VecNormalize(venv)
            stats = files / "normalisation.npz"
            if checkpoint.exists() and stats.exists():
                with np.load(stats) as saved:
                    for name in ("obs_rms", "ret_rms"):
                        rms = getattr(venv, name)
                        rms.mean, rms.var = saved[f"{name}_mean"], saved[f"{name}_var"]
                        rms.count = float(saved[f"{name}_count"])
                return PPO.load(checkpoint, env=venv, device="cpu")
            return PPO("MlpPolicy", venv, n_steps=256, batch_size=64, seed=self.seed,
                       policy_kwargs={"net_arch": list(b.net_arch)}, device="cpu", verbose=0)
        if checkpoint.exists():
            agent = SAC.load(checkpoint, env=venv, device="cpu")
            replay = files / "replay_buffer.pkl"
            if replay.exists():
                agent.load_replay_buffer(replay)
            return agent
        # One update per env step (gradient_steps=-1: as many as the vector step collected);
        # fused Adam is about 15% faster per update on CPU.
        return SAC("MlpPolicy", venv, learning_starts=b.learning_starts, batch_size=256,
                   buffer_size=min(b.max_train_steps + b.expert_train_steps, 1_000_000),
                   train_freq=1, gradient_steps=-1,
                   policy_kwargs={"net_arch": list(b.net_arch),
                                  "optimizer_kwargs": {"fused": True}},
                   seed=self.seed, device="cpu", verbose=0)

    def _state(self) -> BuildState:
        path = self.workdir / "state.json"
        if not path.exists():
            return BuildState(algorithm=self.algorithm)
        raw = read_json(path.read_bytes(), str(path))
        try:
            return BuildState(int(raw["trained_steps"]), bool(raw["medium_reached"]),
                              [(int(t), float(r)) for t, r in raw["evaluations"]],
                              str(raw["algorithm"]), str(raw["checkpoint"]))
        except (KeyError, TypeError, ValueError):
            raise OPPOError(f"{path} is not a build state of this oppo-sb; delete "
                            f"{self.workdir} to start the build afresh") from None

    def _checkpoint(self, agent: Any, state: BuildState,
                    episodes: Sequence[dict[str, np.ndarray]]) -> None:
        """Write the agent, its normalisation or replay buffer and the episodes into a new
        folder, then point state.json at it (one atomic rename) and drop older folders: an
        interruption anywhere leaves the previous checkpoint whole and in use."""
        name = f"checkpoint-{state.trained_steps}"
        files = self.workdir / name
        if files.exists():  # left by an interrupted checkpoint at the same step
            shutil.rmtree(files)
        files.mkdir(parents=True)
        agent.save(files / "behaviour.zip")
        normaliser = agent.get_vec_normalize_env()
        if normaliser is not None:
            stats: dict[str, Any] = {
                f"{rms}_{stat}": np.asarray(getattr(getattr(normaliser, rms), stat))
                for rms in ("obs_rms", "ret_rms") for stat in ("mean", "var", "count")}
            np.savez(files / "normalisation.npz", **stats)
        if hasattr(agent, "save_replay_buffer"):
            agent.save_replay_buffer(files / "replay_buffer.pkl")
        _save_episodes(files / "replay_episodes.npz", episodes)
        state.checkpoint = name
        atomic_bytes(self.workdir / "state.json", json.dumps(asdict(state)).encode())
        for old in self.workdir.glob("checkpoint-*"):
            if old.name != name:
                shutil.rmtree(old, ignore_errors=True)

    def _policy(self, agent: Any, deterministic: bool) -> Callable[[np.ndarray], np.ndarray]:
        """Raw observations in, actions out (normalised first where the agent trained so)."""
        normaliser = agent.get_vec_normalize_env()
        if normaliser is None:
            return lambda obs: agent.predict(obs, deterministic=deterministic)[0]
        return lambda obs: agent.predict(normaliser.normalize_obs(obs),
                                         deterministic=deterministic)[0]

    def evaluate(self, agent: Any) -> float:
        """Mean return over ``eval_episodes`` episodes of the stochastic policy (the one
        whose rollouts are recorded)."""
        n = self.budget.eval_episodes
        episodes = rollouts(self.task.env_id, self._policy(agent, False),
                            seed=10_000 + self.seed, episodes=n, n_envs=n)
        return float(np.mean([e["rewards"].sum() for e in episodes]))

    @one_torch_thread()
    def train_to_medium(self) -> tuple[Any, list[dict[str, np.ndarray]], BuildState]:
        """Train (or resume) the behaviour policy until its evaluation return reaches the
        medium target."""
        from stable_baselines3.common.vec_env import DummyVecEnv

        b = self.budget
        state = self._state()
        if state.algorithm != self.algorithm:
            raise OPPOError(f"{self.workdir} holds a {state.algorithm.upper()} build; resume it "
                            f"with --algorithm {state.algorithm}, or delete that folder to "
                            "start afresh")
        files = self.workdir / state.checkpoint
        replay = _load_episodes(files / "replay_episodes.npz")
        make_env(self.task.env_id).close()  # a clear error before SB3 builds anything
        venv = DummyVecEnv([lambda: EpisodeRecorder(gym.make(self.task.env_id), replay)]
                           * b.n_envs)
        agent = self._agent(venv, files)
        saved = state.trained_steps
        while not state.medium_reached:
            if state.trained_steps >= b.max_train_steps:
                best = max((r for _, r in state.evaluations), default=float("nan"))
                raise OPPOError(
                    f"the behaviour policy did not reach medium ({self.target:.1f}) within "
                    f"{b.max_train_steps} training steps (best evaluation {best:.1f}); raise "
                    "the budget (--max-train-steps)")
            chunk = min(b.eval_every, b.max_train_steps - state.trained_steps)
            agent.learn(chunk, reset_num_timesteps=False)
            state.trained_steps = int(agent.num_timesteps)
            score = self.evaluate(agent)
            state.evaluations.append((state.trained_steps, score))
            state.medium_reached = score >= self.target
            if state.medium_reached or state.trained_steps - saved >= b.checkpoint_every:
                self._checkpoint(agent, state, replay)
                saved = state.trained_steps
            self.progress(f"{self.task.name}: {state.trained_steps} steps, evaluation "
                          f"{score:.1f} (medium target {self.target:.1f})")
        return agent, replay, state

    # ------------------------------------------------------------------------- datasets
    @one_torch_thread()
    def build(self, kinds: Sequence[str] = ("medium", "medium-replay", "random")
              ) -> dict[str, Any]:
        """Write the requested datasets; returns them by kind as ``MinariDataset``s."""

        unknown = [k for k in kinds if k not in ("medium", "medium-replay", "random",
                                                 "expert", "medium-expert")]
        if unknown:
            raise OPPOError(f"unknown dataset kind(s) {', '.join(unknown)}")
        if {"expert", "medium-expert"} & set(kinds) and self.budget.expert_train_steps <= 0:
            raise OPPOError("expert data needs a budget with expert_train_steps > 0")
        check_new_id(*(local_id(self.task.name, k) for k in kinds))
        env = make_env(self.task.env_id)
        episodes: dict[str, list[dict[str, np.ndarray]]] = {}
        recipe: dict[str, Any] = {"budget": asdict(self.budget), "seed": self.seed,
                                  "env_id": self.task.env_id,
                                  "behaviour": f"SB3 {self.algorithm.upper()}"}
        if {"medium", "medium-replay", "medium-expert", "expert"} & set(kinds):
            agent, replay, state = self.train_to_medium()
            recipe["medium_training_steps"] = state.trained_steps
            recipe["medium_evaluation_return"] = state.evaluations[-1][1]
            episodes["medium-replay"] = replay
            if {"medium", "medium-expert"} & set(kinds):
                self.progress(f"{self.task.name}: recording medium rollouts")
                episodes["medium"] = rollouts(
                    self.task.env_id, self._policy(agent, False), seed=self.seed + 1_000_000,
                    steps=self.budget.medium_steps, n_envs=RECORDING_ENVS)
            if {"expert", "medium-expert"} & set(kinds):
                self.progress(f"{self.task.name}: training on to expert")
                agent.learn(self.budget.expert_train_steps, reset_num_timesteps=False)
                recipe["expert_evaluation_return"] = self.evaluate(agent)
                episodes["expert"] = rollouts(
                    self.task.env_id, self._policy(agent, False), seed=self.seed + 2_000_000,
                    steps=self.budget.expert_steps, n_envs=RECORDING_ENVS)
                episodes["medium-expert"] = episodes["medium"] + episodes["expert"]
        if "random" in kinds:
            space = env.action_space
            space.seed(self.seed)
            episodes["random"] = rollouts(
                self.task.env_id, lambda obs: np.stack([space.sample() for _ in obs]),
                seed=self.seed + 3_000_000, steps=self.budget.random_steps,
                n_envs=RECORDING_ENVS)
        out = {}
        for kind in kinds:
            eps = episodes[kind]
            if not eps:
                raise OPPOError(f"no complete episode for {kind}; raise the budget")
            returns = [float(e["rewards"].sum()) for e in eps]
            self.progress(f"{self.task.name}-{kind}: {len(eps)} episodes, "
                          f"{sum(len(e['actions']) for e in eps)} steps, return "
                          f"{np.mean(returns):.1f} +- {np.std(returns):.1f}")
            out[kind] = write_minari(
                local_id(self.task.name, kind), [e["observations"] for e in eps],
                [e["actions"] for e in eps], [e["rewards"] for e in eps],
                env=self.task.env_id, terminations=[e["terminations"] for e in eps],
                ref_min_score=self.task.random_score, ref_max_score=self.task.expert_score,
                algorithm_name=recipe["behaviour"], author="oppo-sb local builder",
                description=f"D4RL-style {kind} data built locally by oppo-sb. Recipe: "
                            f"{json.dumps(recipe)}")
        return out

"""The Minari boundary: dataset ids and aliases, reading, environment specs, reference
scores, writing and new-id checks. Nothing else in oppo-sb calls Minari."""

from __future__ import annotations

import difflib
import logging
import os
import re
import socket
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec

from oppo_sb.data import TrajectoryDataset
from oppo_sb.errors import OPPOError
from oppo_sb.spaces import flat_box, flatten, is_flat, steps_in

LOCAL_NAMESPACE = "oppo-sb"
"""Namespace of datasets built by ``oppo_sb.envs`` (never an official remote id)."""

_ID_RE = re.compile(r"^(?:[\w-]+/)*[\w-]+-v\d+$")
_ALIAS_RE = re.compile(r"^(?P<task>[a-z0-9]+)-(?P<kind>[a-z-]+)$")


@dataclass(frozen=True)
class Task:
    """A benchmark task: its gymnasium env, D4RL's reference returns (random, expert) and the
    SB3 algorithm the local builder trains its behaviour policy with."""

    name: str
    env_id: str
    random_score: float
    expert_score: float
    behaviour: str = "ppo"


TASKS: dict[str, Task] = {
    # D4RL's published reference returns (Fu et al., 2020, infos.py).
    "hopper": Task("hopper", "Hopper-v5", -20.272305, 3234.3),
    "walker2d": Task("walker2d", "Walker2d-v5", 1.629008, 4592.3),
    # PPO's HalfCheetah return grew slowly here (112.8 after 81,920 steps); SAC is quicker.
    "halfcheetah": Task("halfcheetah", "HalfCheetah-v5", -280.178953, 12135.0, "sac"),
    # The toy task of oppo_sb.envs; reference returns measured from its scripted policies
    # (uniform random and goal-seeking behaviour, see oppo_sb.envs.toy).
    "pointgoal": Task("pointgoal", "oppo_sb/PointGoal-v0", -38.0, -9.0),
}
DATASET_KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert")


def local_id(task: str, kind: str, version: int = 0) -> str:
    """Id of a dataset built here, e.g. ``oppo-sb/hopper/medium-v0``."""
    return f"{LOCAL_NAMESPACE}/{task}/{kind}-v{version}"


def parse_alias(alias: str) -> tuple[Task, str] | None:
    """``hopper-medium-replay`` -> (hopper task, "medium-replay"); None if not an alias."""
    match = _ALIAS_RE.match(alias)
    if not match or match["task"] not in TASKS or match["kind"] not in DATASET_KINDS:
        return None
    return TASKS[match["task"]], match["kind"]


def resolve_dataset_id(spec: str) -> str:
    """Turn ``minari:hopper-medium``, ``hopper-medium`` or ``minari:<full id>`` into a Minari id.

    Aliases name datasets built locally by ``oppo-sb datasets build`` (namespace ``oppo-sb``).
    """
    text = spec.strip()
    if text.startswith("minari:"):
        text = text[len("minari:"):]
    if not text:
        raise OPPOError(f"empty dataset id {spec!r}; use minari:<namespace/name-vN> or an alias "
                        f"such as minari:hopper-medium")
    alias = parse_alias(text)
    if alias is not None:
        task, kind = alias
        return local_id(task.name, kind)
    if _ID_RE.match(text):
        return text
    if _ALIAS_RE.match(text) and "-v" not in text:
        aliases = [f"{task}-{kind}" for task in TASKS for kind in DATASET_KINDS]
        near = difflib.get_close_matches(text, aliases, n=1)
        guess = f" (did you mean {near[0]!r}?)" if near else ""
        raise OPPOError(f"unknown dataset alias {text!r}{guess}; aliases are <task>-<kind> with "
                        f"task in {', '.join(TASKS)} and kind in {', '.join(DATASET_KINDS)}, or "
                        "give a full Minari id such as mujoco/hopper/medium-v0")
    raise OPPOError(f"malformed dataset id {text!r}; Minari ids look like "
                    "namespace/name-v0 (e.g. mujoco/hopper/medium-v0)")


def normalized_std(std: float, ref_scores: tuple[float, float] | None) -> float | None:
    """A spread of raw returns on D4RL's scale (no offset): 100 * std / (ref_max - ref_min)."""
    if ref_scores is None:
        return None
    return 100 * std / (ref_scores[1] - ref_scores[0])


def normalized_score(raw: float, ref_scores: tuple[float, float] | None) -> float | None:
    """D4RL's scale: 100 * (raw - ref_min) / (ref_max - ref_min); None when refs are unknown."""
    if ref_scores is None:
        return None
    low, high = ref_scores
    return 100 * (raw - low) / (high - low)


# ------------------------------------------------------------------------------- reading
def minari_env_spec(dataset: Any) -> Any:
    """The EnvSpec a MinariDataset recorded, or None when it recorded none."""
    try:
        return dataset.env_spec
    except Exception:  # a dataset without a recorded environment
        return None


def minari_ref_scores(dataset: Any) -> tuple[float, float] | None:
    """A MinariDataset's (ref_min_score, ref_max_score), or None unless both are set."""
    meta = dataset.storage.metadata
    refs = (meta.get("ref_min_score"), meta.get("ref_max_score"))
    return None if None in refs else (float(refs[0]), float(refs[1]))


DEFAULT_DATASETS_PATH = os.path.join("~", ".minari", "datasets")


def load_minari(spec: str) -> Any:
    """Load a Minari dataset by id (``minari:`` prefix optional): local store first, then
    Minari's own download. Raises one clear line when neither works."""
    import minari

    dataset_id = resolve_dataset_id(spec)
    local = {d for d in minari.list_local_datasets()}
    root = os.environ.get("MINARI_DATASETS_PATH", DEFAULT_DATASETS_PATH)
    if dataset_id in local:
        try:
            return minari.load_dataset(dataset_id)
        except Exception as exc:  # h5py, JSON or Minari's own errors for damaged files
            raise OPPOError(f"local dataset {dataset_id!r} in {root} cannot be read "
                            f"({type(exc).__name__}); its files are damaged: delete that folder "
                            "and rebuild or re-download it") from None
    built_here = _built_here_alias(dataset_id)
    if built_here is not None:  # this namespace exists only where oppo-sb builds it
        raise OPPOError(f"dataset {dataset_id!r} is not in the local Minari store ({root}); "
                        f"it is built here, not downloaded: 'oppo-sb datasets build "
                        f"{built_here}', or set MINARI_DATASETS_PATH to the store that has it")
    try:
        reason = _unreachable_remote()
        if reason is None:
            with _quiet_remote_client():
                return minari.load_dataset(dataset_id, download=True)
    except Exception as exc:  # network down, unknown remote id, server error
        reason = _download_failure(exc)
    raise OPPOError(
        f"dataset {dataset_id!r} is not in the local Minari store ({root}) and could not "
        f"be downloaded ({reason}); build it locally with 'oppo-sb datasets build', "
        "check the id with 'oppo-sb datasets list', or set MINARI_DATASETS_PATH")


def _built_here_alias(dataset_id: str) -> str | None:
    """The alias ``oppo-sb datasets build`` takes for a locally built id
    (``oppo-sb/hopper/medium-v0`` -> ``hopper-medium``), or None for any other id."""
    parts = dataset_id.split("/")
    if len(parts) != 3 or parts[0] != LOCAL_NAMESPACE:
        return None
    alias = f"{parts[1]}-{parts[2].rsplit('-v', 1)[0]}"
    return alias if parse_alias(alias) is not None else None


def _unreachable_remote(timeout: float = 5.0) -> str | None:
    """Why Minari's remote cannot be reached, found in at most ``timeout`` seconds, or None
    when it may be: without it a machine with no network waits out the remote client's
    retries (about 40 s) in silence. Only a direct connection is tried: behind a proxy, with
    HF_HUB_OFFLINE set (the client then refuses at once) or for a remote of an unknown kind,
    the client's own attempt decides."""
    if any(os.environ.get(v) for v in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy")):
        return None
    if os.environ.get("HF_HUB_OFFLINE", "").upper() in ("1", "ON", "YES", "TRUE"):
        return None
    remote = os.environ.get("MINARI_REMOTE", "hf://farama-minari")
    endpoint = {"hf": os.environ.get("HF_ENDPOINT", "https://huggingface.co"),
                "gcp": "https://storage.googleapis.com"}.get(remote.partition("://")[0])
    url = urlsplit(endpoint or "")
    if not url.hostname:
        return None
    port = url.port or (80 if url.scheme == "http" else 443)
    try:
        socket.create_connection((url.hostname, port), timeout=timeout).close()
    except OSError as exc:
        return f"no network: {remote} cannot be reached, {url.hostname}: {exc.strerror or exc}"
    return None


@contextmanager
def _quiet_remote_client() -> Iterator[None]:
    """Keep the Hugging Face client's per-retry warnings off the terminal while Minari
    downloads: a failed download is reported once, in the error that follows."""
    with suppress(ImportError):  # imported first: importing it sets its logger's level
        import huggingface_hub.utils.logging  # noqa: F401
    client = logging.getLogger("huggingface_hub")
    level = client.level
    client.setLevel(logging.ERROR)
    try:
        yield
    finally:
        client.setLevel(level)


def _download_failure(exc: BaseException) -> str:
    """Why Minari's download failed, from the exception and its causes: its remote client
    missing, the remote out of reach (socket and HTTP clients' connection errors are
    ``OSError`` or named ``Connect...`` / ``...Timeout``), or the id not on the remote."""
    chain: list[BaseException] = []
    cause: BaseException | None = exc
    while cause is not None and cause not in chain:
        chain.append(cause)
        cause = cause.__cause__ or cause.__context__
    if any(isinstance(c, ImportError) for c in chain):
        return "Minari's remote support is not installed: pip install 'minari[hf]'"
    names = [type(c).__name__ for c in chain]
    if "OfflineModeIsEnabled" in names:
        return "downloads are switched off: HF_HUB_OFFLINE is set"
    if any(isinstance(c, OSError) for c in chain) or any(
            "Connect" in n or "Timeout" in n for n in names):
        remote = os.environ.get("MINARI_REMOTE", "Minari's remote (the Hugging Face Hub)")
        return f"no network: {remote} cannot be reached"
    return "no such remote dataset"


def as_trajectory_dataset(dataset: Any) -> TrajectoryDataset:
    """Accept a TrajectoryDataset, a MinariDataset or a dataset id string."""
    if isinstance(dataset, TrajectoryDataset):
        return dataset
    if isinstance(dataset, (str, os.PathLike)):
        return read_minari(load_minari(str(dataset)))
    if hasattr(dataset, "iterate_episodes"):
        return read_minari(dataset)
    raise OPPOError(f"cannot read a dataset from {type(dataset).__name__}; pass a "
                    "minari.MinariDataset, a Minari id string or a TrajectoryDataset")


def episode_observations(space: gym.spaces.Space[Any], episode: Any) -> np.ndarray:
    """A Minari episode's T+1 observations as (T+1, S) flat arrays (structured spaces, such
    as the mazes' Dict, flattened as ``gymnasium.spaces.flatten`` does)."""
    if is_flat(space):
        return np.asarray(episode.observations)
    return flatten(space, episode.observations, batched=True)[0]


def read_minari(dataset: Any) -> TrajectoryDataset:
    """Read a ``minari.MinariDataset``; its T+1 observations are aligned as ``obs[:-1]``.
    The dataset keeps the Minari observation space (Dict observations stay a Dict space)
    and holds the observations flattened."""
    obs_space, act_space = dataset.observation_space, dataset.action_space
    if not is_flat(act_space):
        raise OPPOError(f"OPPO needs continuous actions (a 1-D Box), the dataset has "
                        f"{act_space}; discrete or structured actions are not supported")
    flat_box(obs_space)  # a space OPPO cannot flatten is refused before any reading
    observations, actions, rewards, ids = [], [], [], []
    try:
        for episode in dataset.iterate_episodes():
            observations.append(episode_observations(obs_space, episode)[:-1])
            actions.append(np.asarray(episode.actions))
            rewards.append(np.asarray(episode.rewards))
            ids.append(int(episode.id))
    except OPPOError:
        raise
    except (OSError, KeyError, ValueError) as exc:  # h5py reports damage as these
        raise OPPOError(f"dataset {dataset.id!r} cannot be read ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0][:80]}); its files are damaged: delete "
                        "and rebuild or re-download it") from None
    storage = dataset.storage  # a filtered or split dataset keeps its whole one's storage
    return TrajectoryDataset(observations, actions, rewards, ids, dataset_id=dataset.id,
               observation_space=obs_space, action_space=act_space,
               env_spec=minari_env_spec(dataset), ref_scores=minari_ref_scores(dataset),
               whole=(storage.total_episodes, storage.total_steps))


# ------------------------------------------------------------------------------- writing
class _Described(gym.Env[np.ndarray, np.ndarray]):
    """Stands in for an env Minari should record but not build (its spec and spaces)."""

    def __init__(self, spec: EnvSpec, observation_space: gym.spaces.Space[Any],
                 action_space: gym.spaces.Space[Any]) -> None:
        self.spec = spec
        self.observation_space = observation_space
        self.action_space = action_space


def local_ids() -> list[str]:
    """Ids in the local Minari store, sorted."""
    import minari

    return sorted(minari.list_local_datasets())


def local_summary(dataset_id: str) -> tuple[int, int, float, float]:
    """(episodes, steps, lowest return, highest return) of a local dataset."""
    dataset = load_minari(dataset_id)
    returns = [float(np.sum(e["rewards"])) for e in
               dataset.storage.get_episodes(range(dataset.total_episodes))]
    return dataset.total_episodes, dataset.total_steps, min(returns), max(returns)


def delete_local(dataset_id: str) -> None:
    """Remove a local dataset if it exists."""
    import minari

    if dataset_id in minari.list_local_datasets():
        minari.delete_dataset(dataset_id)


def check_new_id(*dataset_ids: str) -> None:
    """Refuse ids the local Minari store already holds (call it before costly work)."""
    import minari

    taken = [i for i in dataset_ids if i in minari.list_local_datasets()]
    if taken:
        names = ", ".join(repr(i) for i in taken)
        one = len(taken) == 1
        raise OPPOError(f"{'dataset' if one else 'datasets'} {names} already "
                        f"{'exists' if one else 'exist'} locally; delete "
                        f"{'it' if one else 'them'} with 'minari delete {' '.join(taken)}' "
                        f"or choose another id")


def write_minari(dataset_id: str, observations: Sequence[Any],
                 actions: Sequence[np.ndarray], rewards: Sequence[np.ndarray],
                 env: Any, terminations: Sequence[np.ndarray] | None = None,
                 spaces: tuple[gym.spaces.Space[Any], gym.spaces.Space[Any]] | None = None,
                 **metadata: Any) -> Any:
    """Store episodes as a local Minari dataset and return it.

    :param observations: per episode (T+1, S), the reset observation first (Minari's layout),
        or for a structured space a dict (tuple) of (T+1, ...) arrays, kept as they are
    :param actions: per episode (T, A)
    :param rewards: per episode (T,)
    :param env: env id, ``EnvSpec`` or env (recorded so ``recover_environment`` works)
    :param terminations: per episode (T,) bool; default: never terminated, truncated at the end
    :param spaces: (observation, action) spaces; given with an env id, the env is recorded
        by its registered spec without being built (its dependencies may be absent); with
        ``env=None``, the dataset records these spaces and no env
    :param metadata: passed to ``minari.create_dataset_from_buffers`` (ref scores, author...)
    """
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    check_new_id(dataset_id)
    buffers = []
    for k, (obs, act, rew) in enumerate(zip(observations, actions, rewards, strict=True)):
        steps = len(act)
        structured = isinstance(obs, dict | tuple)
        if (steps_in(obs) if structured else len(obs)) != steps + 1 or len(rew) != steps:
            raise OPPOError(f"episode {k}: need T+1 observations and T rewards for T actions")
        term = np.zeros(steps, bool) if terminations is None else np.asarray(terminations[k])
        trunc = np.zeros(steps, bool)
        if not term[-1]:
            trunc[-1] = True
        buffers.append(EpisodeBuffer(
            id=k, observations=obs if structured else np.asarray(obs, np.float32),
            actions=np.asarray(act, np.float32), rewards=np.asarray(rew, np.float64).tolist(),
            terminations=term.tolist(), truncations=trunc.tolist()))
    if spaces is not None and isinstance(env, (str, EnvSpec)):
        env = _Described(gym.spec(env) if isinstance(env, str) else env, *spaces)
    elif spaces is not None and env is None:
        metadata.update(observation_space=spaces[0], action_space=spaces[1])
    with warnings.catch_warnings():
        # Minari recommends author, permalink and eval env; their absence is not an error.
        warnings.filterwarnings("ignore", message=".* is set to None", category=UserWarning)
        return minari.create_dataset_from_buffers(dataset_id, buffers, env=env, **metadata)

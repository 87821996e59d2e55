"""Dataset ids, parsed in one place: ``minari:<full id>`` and short aliases."""

from __future__ import annotations

import re
from dataclasses import dataclass

from oppo_sb.errors import OPPOError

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
KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert")


def local_id(task: str, kind: str, version: int = 0) -> str:
    """Id of a dataset built here, e.g. ``oppo-sb/hopper/medium-v0``."""
    return f"{LOCAL_NAMESPACE}/{task}/{kind}-v{version}"


def parse_alias(alias: str) -> tuple[Task, str] | None:
    """``hopper-medium-replay`` -> (hopper task, "medium-replay"); None if not an alias."""
    match = _ALIAS_RE.match(alias)
    if not match or match["task"] not in TASKS or match["kind"] not in KINDS:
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
        raise OPPOError(f"unknown dataset alias {text!r}; aliases are <task>-<kind> with task "
                        f"in {', '.join(TASKS)} and kind in {', '.join(KINDS)}, or give a "
                        "full Minari id such as mujoco/hopper/medium-v0")
    raise OPPOError(f"malformed dataset id {text!r}; Minari ids look like "
                    "namespace/name-v0 (e.g. mujoco/hopper/medium-v0)")


def normalized_score(raw: float, ref_scores: tuple[float, float] | None) -> float | None:
    """D4RL's scale: 100 * (raw - ref_min) / (ref_max - ref_min); None when refs are unknown."""
    if ref_scores is None:
        return None
    low, high = ref_scores
    return 100 * (raw - low) / (high - low)

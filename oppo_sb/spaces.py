"""Structured observations (Dict, Tuple, a Box of any shape, Discrete) as the flat vector
OPPO's networks read, laid out as ``gymnasium.spaces.flatten`` lays them out.

Minari's goal-conditioned datasets (point and ant mazes) record ``Dict`` observations; a
model built on such a space keeps it and flattens each observation on the way in, so
``predict`` takes what the env returns, single or VecEnv-batched.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from oppo_sb.errors import OPPOError

Path = tuple[Any, ...]
"""Keys (Dict) and indices (Tuple) from the top of a space down to one leaf."""


def is_flat(space: gym.spaces.Space[Any]) -> bool:
    """A 1-D Box: what the networks read as it is."""
    return isinstance(space, gym.spaces.Box) and len(space.shape) == 1


def leaves(space: gym.spaces.Space[Any], path: Path = ()) -> Iterator[tuple[Path, Any]]:
    """(path, Box or Discrete) for every leaf, in ``gymnasium.spaces.flatten``'s order."""
    if isinstance(space, gym.spaces.Dict):
        for key, sub in space.spaces.items():
            yield from leaves(sub, (*path, key))
    elif isinstance(space, gym.spaces.Tuple):
        for index, sub in enumerate(space.spaces):
            yield from leaves(sub, (*path, index))
    elif isinstance(space, gym.spaces.Box | gym.spaces.Discrete):
        yield path, space
    else:
        where = f" (at {_name(path)})" if path else ""
        raise OPPOError(f"OPPO reads observations built of Box, Discrete, Dict and Tuple "
                        f"spaces; this one holds {space}{where}: wrap the env or convert the "
                        "dataset to one of those")


def layout(space: gym.spaces.Space[Any]) -> tuple[tuple[Path, str, Any], ...]:
    """(path, kind, shape or size) of every leaf: what two spaces must share for one's
    observations to be read as the other's (bounds may differ)."""
    return tuple((path, type(leaf).__name__, tuple(leaf.shape) if isinstance(
        leaf, gym.spaces.Box) else (int(leaf.n), int(leaf.start))) for path, leaf in leaves(space))


def flat_box(space: gym.spaces.Space[Any]) -> gym.spaces.Box:
    """The flat float32 Box a structured space flattens to (a 1-D Box is returned as is);
    a Discrete leaf becomes its one-hot block."""
    if is_flat(space):
        assert isinstance(space, gym.spaces.Box)
        return space
    lows, highs = [], []
    for _, leaf in leaves(space):
        if isinstance(leaf, gym.spaces.Discrete):
            lows.append(np.zeros(int(leaf.n)))
            highs.append(np.ones(int(leaf.n)))
        else:
            lows.append(np.asarray(leaf.low, np.float64).reshape(-1))
            highs.append(np.asarray(leaf.high, np.float64).reshape(-1))
    low, high = np.concatenate(lows), np.concatenate(highs)
    if len(low) == 0:
        raise OPPOError(f"the observation space {space} holds no values to read")
    return gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


def flatten(space: gym.spaces.Space[Any], observation: Any, batched: bool | None = None
            ) -> tuple[np.ndarray, bool]:
    """``observation`` of ``space`` as (N, D) float32, and whether it was a single one.

    :param batched: True: every leaf has a leading N (a VecEnv batch, an episode's steps);
        False: a single observation; None: told apart by the leaves' shapes
    """
    parts, count, single = [], None, None
    for path, leaf in leaves(space):
        value = _pick(observation, path)
        try:
            array = np.asarray(value)
        except (TypeError, ValueError):
            raise OPPOError(f"observation {_name(path)} is not an array of numbers") from None
        shape = tuple(leaf.shape)
        one = array.shape == shape if batched is None else not batched
        if (one and array.shape != shape) or (not one and array.shape[1:] != shape):
            raise OPPOError(f"observation {_name(path)} has shape {array.shape}; the space "
                            f"{leaf} expects {shape} or (n_envs, *{shape})")
        array = array[None] if one else array
        if (count is not None and len(array) != count) or (single is not None and one != single):
            raise OPPOError(f"observation {_name(path)} has shape {array.shape[0 if one else 1:]}"
                            "; every part of one observation must share its batch size")
        count, single = len(array), one
        if isinstance(leaf, gym.spaces.Discrete):
            parts.append(_one_hot(array, leaf, path))
        else:
            if array.dtype.kind not in "biuf":
                raise OPPOError(f"observation {_name(path)} holds {array.dtype}, not numbers")
            parts.append(array.reshape(count, -1).astype(np.float32))
    return np.concatenate(parts, axis=1), bool(single)


def steps_in(observations: Any) -> int:
    """The leading length of a structured batch (a dict or tuple of arrays, nested)."""
    while isinstance(observations, Mapping | tuple):
        observations = (next(iter(observations.values())) if isinstance(observations, Mapping)
                        else observations[0])
    return len(observations)


def _one_hot(array: np.ndarray, leaf: gym.spaces.Discrete, path: Path) -> np.ndarray:
    index = array.astype(np.int64) - int(leaf.start) if array.dtype.kind in "biu" else None
    if index is None or (index < 0).any() or (index >= int(leaf.n)).any():
        raise OPPOError(f"observation {_name(path)} must be integers in [{leaf.start}, "
                        f"{int(leaf.start) + int(leaf.n)}) for {leaf}")
    out = np.zeros((len(index), int(leaf.n)), np.float32)
    out[np.arange(len(index)), index] = 1.0
    return out


def _pick(observation: Any, path: Path) -> Any:
    value = observation
    for depth, step in enumerate(path):
        if isinstance(step, str) or not isinstance(value, tuple | list):
            if not isinstance(value, Mapping) or step not in value:
                raise OPPOError(f"observation lacks {_name(path[:depth + 1])}; give the "
                                "observation the env returns (its space's keys)")
        elif step >= len(value):
            raise OPPOError(f"observation lacks {_name(path[:depth + 1])}; give the "
                            "observation the env returns")
        value = value[step]
    return value


def _name(path: Path) -> str:
    return "".join(f"[{step!r}]" for step in path) or "(the whole observation)"

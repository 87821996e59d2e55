"""Import robomimic's HDF5 demonstrations (Lift, Can) into Minari datasets.

robomimic's layout: ``data`` carries ``env_args`` (JSON with ``env_name``) as an attribute
and one group per demonstration, ``data/demo_N/{obs/<key>, next_obs/<key>, actions,
rewards, dones}``; the optional ``mask`` group lists demo names per filter key (for the
multi-operator datasets ``better`` / ``okay`` / ``worse``). Observations are the
low-dimensional keys of :data:`oppo_sb.envs.manipulation.OBS_KEYS`, concatenated in that
order, so the imported data matches the ``oppo_sb/Lift-v0`` / ``oppo_sb/Can-v0`` envs.
Reading needs h5py only (Minari's ``hdf5`` extra); robosuite is not needed.
"""

from __future__ import annotations

import json
import os
import re
from typing import Any

import gymnasium as gym
import numpy as np

from oppo_sb.envs.manipulation import OBS_KEYS, OBS_SIZES, TASKS
from oppo_sb.errors import OPPOError
from oppo_sb.minari_io import write_minari

ENV_NAMES = {robosuite_name: ours for ours, robosuite_name in TASKS.items()}


def _demo_number(name: str) -> int:
    match = re.fullmatch(r"demo_(\d+)", name)
    return int(match.group(1)) if match else -1


def import_robomimic(path: str | os.PathLike[str], dataset_id: str) -> Any:
    """Write the demonstrations in robomimic file ``path`` as Minari dataset ``dataset_id``.

    Episode ids follow the demo numbers' order; the description records the source file,
    its ``env_args`` and, per ``mask`` filter key, which episodes it holds.
    """
    import h5py

    try:
        fh = h5py.File(path, "r")
    except (OSError, FileNotFoundError) as exc:
        raise OPPOError(f"cannot read {path} as HDF5 ({exc})") from None
    with fh:
        if "data" not in fh:
            raise OPPOError(f"{path} has no 'data' group; is it a robomimic dataset?")
        data = fh["data"]
        try:
            env_args = json.loads(data.attrs["env_args"])
            env_name = env_args["env_name"]
        except (KeyError, TypeError, json.JSONDecodeError):
            raise OPPOError(f"{path}: data has no readable 'env_args' attribute") from None
        if env_name not in ENV_NAMES:
            raise OPPOError(f"{path} holds {env_name!r} demonstrations; the importer knows "
                            f"{', '.join(ENV_NAMES)}")
        names = sorted((n for n in data if _demo_number(n) >= 0), key=_demo_number)
        if not names:
            raise OPPOError(f"{path} has no data/demo_N groups")
        observations, actions, rewards = [], [], []
        for name in names:
            demo = data[name]
            missing = [k for k in OBS_KEYS if k not in demo.get("obs", {})]
            if missing or "actions" not in demo or "rewards" not in demo:
                needed = ", ".join(f"obs/{k}" for k in OBS_KEYS)
                raise OPPOError(f"{path}: {name} lacks {', '.join(missing) or 'actions/rewards'}"
                                f"; low-dimensional robomimic data needs {needed}")
            obs = np.concatenate([np.asarray(demo["obs"][k], np.float32) for k in OBS_KEYS], 1)
            if "next_obs" in demo and all(k in demo["next_obs"] for k in OBS_KEYS):
                last = np.concatenate([np.asarray(demo["next_obs"][k][-1:], np.float32)
                                       for k in OBS_KEYS], 1)
            else:
                last = obs[-1:]
            act = np.asarray(demo["actions"], np.float32)
            if len(act) != len(obs):
                raise OPPOError(f"{path}: {name} has {len(obs)} observations but {len(act)} "
                                "actions")
            observations.append(np.concatenate([obs, last]))
            actions.append(act)
            rewards.append(np.asarray(demo["rewards"], np.float64))
        masks = {}
        if "mask" in fh:
            position = {n: i for i, n in enumerate(names)}
            for key in fh["mask"]:
                members = [m.decode() if isinstance(m, bytes) else str(m)
                           for m in fh["mask"][key][()]]
                masks[key] = sorted(position[m] for m in members if m in position)
    task = ENV_NAMES[env_name]
    if observations[0].shape[1] != OBS_SIZES[task]:
        raise OPPOError(f"{path}: {task} observations ({', '.join(OBS_KEYS)}) should have "
                        f"{OBS_SIZES[task]} values, the file's have {observations[0].shape[1]}")
    obs_space = gym.spaces.Box(-np.inf, np.inf, (observations[0].shape[1],), np.float32)
    act_space = gym.spaces.Box(-1.0, 1.0, (actions[0].shape[1],), np.float32)
    description = json.dumps({"source": os.fspath(path), "env_args": env_args,
                              "masks": masks, "obs_keys": list(OBS_KEYS)})
    return write_minari(dataset_id, observations, actions, rewards,
                        env=f"oppo_sb/{task}-v0", spaces=(obs_space, act_space),
                        algorithm_name="human demonstrations (robomimic)",
                        author="robomimic import by oppo-sb",
                        description=f"robomimic {task} demonstrations: {description}")

"""robosuite's Lift and Can (Panda arm, object-state observations) as gymnasium environments.

Registered as ``oppo_sb/Lift-v0`` and ``oppo_sb/Can-v0`` when ``oppo_sb.envs`` is imported;
``gymnasium.make`` needs robosuite 1.5.2 (see the README for its install command).

Observations follow robomimic's low-dimensional layout, concatenated in this order:
``object`` (see :data:`OBJECT_KEYS`), ``robot0_eef_pos``, ``robot0_eef_quat``,
``robot0_gripper_qpos``; so datasets imported from robomimic's HDF5 files and rollouts of
these envs line up. Actions are robosuite's default Panda controller (end-effector deltas,
rotation deltas, gripper), in [-1, 1]^7. The reward is robosuite's shaped task progress in
[0, 1] (1 once the task is solved), ``info["success"]`` says whether it is now and
``info["is_success"]`` whether it was at any step of the episode (the key SB3's
``EvalCallback`` reads for its success rate); reaching the horizon is ``truncated``; the
task never ``terminates``.
"""

from __future__ import annotations

import contextlib
import io
import logging
from typing import Any

import gymnasium as gym
import numpy as np

from oppo_sb.errors import OPPOError

OBS_KEYS = ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
"""robomimic's low-dimensional observation keys, in the order they are concatenated."""
TASKS = {"Lift": "Lift", "Can": "PickPlaceCan"}
"""Our names -> robosuite environment names."""
OBJECT_KEYS = {"Lift": ("cube_pos", "cube_quat", "gripper_to_cube_pos"),
               "Can": ("Can_pos", "Can_quat", "Can_to_robot0_eef_pos", "Can_to_robot0_eef_quat")}
"""robosuite observables that make up robomimic's ``object`` vector, in its order (robosuite
1.5's own ``object-state`` orders Can's differently), so the object's position comes first."""
OBS_SIZES = {"Lift": 19, "Can": 23}
"""Observation sizes: object-state (10 for Lift's cube, 14 for the can) + 3 + 4 + 2."""
HORIZON = 400
"""Steps per episode (robomimic's rollout horizon for both tasks)."""
INSTALL = ("pip install 'oppo-sb[robosuite]' && pip install --no-deps robosuite==1.5.2 "
           "(robosuite's mink dependency pins numpy<2, which minari cannot use)")


def import_robosuite() -> Any:
    """robosuite, without its import-time notes about optional robots and macro files."""
    logger = logging.getLogger("robosuite_logs")
    logger.disabled = True
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            import robosuite
    except ImportError as exc:
        raise OPPOError(f"the manipulation tasks need robosuite ({exc.name} is missing): "
                        f"{INSTALL}") from None
    finally:
        logger.disabled = False
    logger.setLevel(logging.WARNING)
    return robosuite


class ManipulationEnv(gym.Env[np.ndarray, np.ndarray]):
    """One robosuite task with a Panda arm, no rendering.

    :param task: ``Lift`` or ``Can``
    :param horizon: episode length (the TimeLimit of the registered ids enforces it)
    :param control_freq: controller steps per simulated second (robosuite's default 20)
    """

    metadata = {"render_modes": []}  # noqa: RUF012 (gymnasium's convention)

    def __init__(self, task: str = "Lift", horizon: int = HORIZON, control_freq: int = 20
                 ) -> None:
        if task not in TASKS:
            raise OPPOError(f"unknown manipulation task {task!r}; choose one of "
                            f"{', '.join(TASKS)}")
        suite = import_robosuite()
        self.task = task
        self._env = suite.make(TASKS[task], robots="Panda", has_renderer=False,
                               has_offscreen_renderer=False, use_camera_obs=False,
                               use_object_obs=True, reward_shaping=True, reward_scale=1.0,
                               control_freq=control_freq, horizon=horizon, ignore_done=True,
                               hard_reset=False, seed=0)  # the same first placement always
        low, high = self._env.action_spec
        self._low, self._high = low, high
        self.action_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32))
        self._object_keys = OBJECT_KEYS[task]
        self._succeeded = False
        size = len(self._flatten(self._env.reset()))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)

    def _flatten(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        parts = [*(obs[k] for k in self._object_keys), obs["robot0_eef_pos"],
                 obs["robot0_eef_quat"], obs["robot0_gripper_qpos"]]
        return np.concatenate(parts).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            # robosuite's object placement draws from this generator (shared by reference)
            self._env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        obs = self._env.reset()
        self._succeeded = False
        return self._flatten(obs), {"success": False, "is_success": False}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.clip(np.asarray(action, np.float64), self._low, self._high)
        obs, reward, _, _ = self._env.step(action)
        success = bool(self._env._check_success())
        self._succeeded = self._succeeded or success
        info = {"success": success, "is_success": self._succeeded}
        return self._flatten(obs), float(reward), False, False, info

    @property
    def sim(self) -> Any:
        """robosuite's simulation (for scripted demonstrators)."""
        return self._env.sim

    @property
    def robosuite_env(self) -> Any:
        return self._env

    def close(self) -> None:
        self._env.close()


def register() -> None:
    for task in TASKS:
        env_id = f"oppo_sb/{task}-v0"
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="oppo_sb.envs.manipulation:ManipulationEnv",
                         kwargs={"task": task}, max_episode_steps=HORIZON)

"""Scripted demonstrations for Lift and Can, with a proficiency setting.

robomimic's human datasets cannot be downloaded here, so a waypoint demonstrator stands in
for its operators: it moves the end effector above the object, descends, closes the gripper,
lifts, and (Can) carries the can over its bin and lets go. An operator's skill is the
standard deviation of Gaussian noise added to every action:

- ``proficient``: one operator, noise 0.05 (robomimic's "PH", one proficient human);
- ``mixed``: three operators, noise 0.05 / 0.3 / 0.8, in equal shares (robomimic's "MH",
  several operators of mixed skill); each episode records its operator in ``skills``.

An episode ends 10 steps after the first success or at the horizon.

A long recording (Can's 200 mixed demonstrations take over half an hour of a core) can keep a
checkpoint: every ``checkpoint_every`` episodes the finished ones and the noise stream's
state go to one ``.npz`` file (no pickle), and a rerun with the same file carries on, with
the same data as one uninterrupted run.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from oppo_sb.errors import OPPOError

PROFICIENCY = {"proficient": (0.05,), "mixed": (0.05, 0.3, 0.8)}
GAIN = 10.0
"""Proportional gain from position error (m) to the controller's [-1, 1] delta action."""


class Waypoints:
    """The demonstrator's state machine for one episode."""

    def __init__(self, task: str, env: Any) -> None:
        self.task = task
        self.env = env.unwrapped
        self.phase, self.steps_in_phase = 0, 0
        self.anchor = np.zeros(3)
        inner = self.env.robosuite_env
        self.goal = (inner.target_bin_placements[inner.object_id].copy() if task == "Can"
                     else np.zeros(3))
        self.carry_height = inner.bin2_pos[2] + 0.25 if task == "Can" else None

    def act(self, obs: np.ndarray) -> np.ndarray:
        obj = obs[0:3]
        eef = obs[-9:-6]  # robot0_eef_pos sits before the quaternion and the gripper
        phase = self.phase
        if phase == 0:  # above the object, open
            target, grip, done = obj + np.array([0.0, 0.0, 0.08]), -1.0, 0.02
        elif phase == 1:  # down to it
            target, grip, done = obj + np.array([0.0, 0.0, -0.005]), -1.0, 0.01
        elif phase == 2:  # close
            target, grip, done = eef, 1.0, None
        elif phase == 3:  # lift
            height = self.carry_height if self.carry_height is not None else self.anchor[2] + 0.25
            target, grip, done = np.array([*self.anchor[:2], height]), 1.0, 0.03
        else:  # Can: over the bin, then let go
            target, grip, done = np.array([*self.goal[:2], self.carry_height]), 1.0, 0.02
            if phase == 5:
                grip = -1.0
        error = target - eef
        action = np.zeros(7)
        action[:3] = np.clip(GAIN * error, -1, 1)
        action[6] = grip
        self.steps_in_phase += 1
        reached = bool(done is not None and np.linalg.norm(error) < done)
        if phase == 1 and self.steps_in_phase > 40:
            reached = True
        if phase == 2 and self.steps_in_phase >= 10:
            reached, self.anchor = True, obj.copy()
        if phase == 3 and self.task == "Lift":
            reached = False  # Lift ends when the cube is up
        if phase == 4 and (reached or self.steps_in_phase > 150):
            reached = True
        if reached and phase < 5:
            self.phase, self.steps_in_phase = phase + 1, 0
        return action


def scripted_demos(task: str, episodes: int, proficiency: str = "proficient", seed: int = 0,
                   env: Any = None, checkpoint: str | Path | None = None,
                   checkpoint_every: int = 10) -> dict[str, list[Any]]:
    """Roll out the demonstrator. Returns Minari-style per-episode lists ``observations``
    (T+1, S), ``actions`` (T, 7), ``rewards`` (T,), plus ``success`` and ``skills`` (the
    operator's noise). ``env``: the environment, or a function that makes it (called once
    the checkpoint has been read, so a bad one fails before the robot is built). With
    ``checkpoint``, resumes from that file where it exists and saves to it every
    ``checkpoint_every`` episodes."""
    import gymnasium as gym

    if proficiency not in PROFICIENCY:
        raise OPPOError(f"unknown proficiency {proficiency!r}; choose "
                        f"{' or '.join(PROFICIENCY)}")
    rng = np.random.default_rng(seed)
    operators = PROFICIENCY[proficiency]
    out: dict[str, list[Any]] = {"observations": [], "actions": [], "rewards": [],
                                 "success": [], "skills": []}
    recipe = {"task": task, "proficiency": proficiency, "seed": seed}
    if checkpoint is not None and Path(checkpoint).exists():  # before building the robot
        out = _resume(Path(checkpoint), recipe, rng)
    if env is None:
        env = gym.make(f"oppo_sb/{task}-v0")
    elif not isinstance(env, gym.Env) and callable(env):
        env = env()
    for k in range(len(out["actions"]), episodes):
        noise = operators[k % len(operators)]
        obs, _ = env.reset(seed=seed * 100_003 + k)
        script = Waypoints(task, env)
        observations, actions, rewards = [obs], [], []
        first_success, done = None, False
        while not done:
            action = script.act(obs)
            action[:6] += noise * rng.normal(size=6)  # the gripper command stays clean
            action = np.clip(action, -1, 1)
            obs, reward, terminated, truncated, info = env.step(action)
            observations.append(obs)
            actions.append(action.astype(np.float32))
            rewards.append(float(reward))
            if info["success"] and first_success is None:
                first_success = len(actions)
            done = terminated or truncated or (
                first_success is not None and len(actions) >= first_success + 10)
        out["observations"].append(np.asarray(observations, np.float32))
        out["actions"].append(np.asarray(actions))
        out["rewards"].append(np.asarray(rewards))
        out["success"].append(first_success is not None)
        out["skills"].append(noise)
        if checkpoint is not None and ((k + 1) % checkpoint_every == 0 or k + 1 == episodes):
            _save_checkpoint(Path(checkpoint), recipe, out, rng)
    return {key: value[:episodes] for key, value in out.items()}


def _save_checkpoint(path: Path, recipe: dict[str, Any], out: dict[str, list[Any]],
                     rng: np.random.Generator) -> None:
    from oppo_sb.save_util import atomic_bytes

    meta = {**recipe, "success": out["success"], "skills": out["skills"],
            "rng": rng.bit_generator.state}
    arrays = {f"{key}_{i}": value for key in ("observations", "actions", "rewards")
              for i, value in enumerate(out[key])}
    buffer = io.BytesIO()
    np.savez(buffer, meta=np.array(json.dumps(meta)), **arrays)
    atomic_bytes(path, buffer.getvalue())


def _resume(path: Path, recipe: dict[str, Any], rng: np.random.Generator
            ) -> dict[str, list[Any]]:
    """The episodes saved in ``path`` (made by the same recipe), with ``rng`` set to the
    noise stream's state after them."""
    try:
        with np.load(path, allow_pickle=False) as saved:
            meta = json.loads(str(saved["meta"]))
            count = len(meta["success"])
            out = {key: [saved[f"{key}_{i}"] for i in range(count)]
                   for key in ("observations", "actions", "rewards")}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise OPPOError(f"cannot resume from {path}: not a demonstration checkpoint "
                        f"({type(exc).__name__}); delete it to start afresh") from None
    made = {key: meta.get(key) for key in recipe}
    if made != recipe:
        raise OPPOError(f"{path} holds demonstrations of {made}, not {recipe}; pass the "
                        "same task, proficiency and seed, or another checkpoint file")
    rng.bit_generator.state = meta["rng"]
    return {**out, "success": meta["success"], "skills": meta["skills"]}


def record_demos(task: str, episodes: int, proficiency: str = "proficient", seed: int = 0,
                 dataset_id: str | None = None, checkpoint: str | Path | None = None
                 ) -> tuple[Any, dict[str, Any]]:
    """Collect :func:`scripted_demos` and write them as Minari dataset ``dataset_id``
    (default ``oppo-sb/<task>/<proficiency>-v0``). Returns the dataset and a summary (each
    episode's success and operator noise), which the dataset's description also holds.
    ``checkpoint``: resume from / save progress to that file; deleted once the dataset is
    written."""
    import gymnasium as gym

    from oppo_sb.minari_io import check_new_id, write_minari

    dataset_id = dataset_id or f"oppo-sb/{task.lower()}/{proficiency}-v0"
    check_new_id(dataset_id)  # before minutes of simulation, not after
    made: list[Any] = []

    def make_env() -> Any:  # scripted_demos calls it once, after reading the checkpoint
        made.append(gym.make(f"oppo_sb/{task}-v0"))
        return made[0]

    demos = scripted_demos(task, episodes, proficiency, seed, env=make_env,
                           checkpoint=checkpoint)
    (env,) = made
    summary = {"proficiency": proficiency, "seed": seed,
               "success": [bool(x) for x in demos["success"]],
               "operator_noise": [float(x) for x in demos["skills"]]}
    dataset = write_minari(dataset_id, demos["observations"], demos["actions"],
                           demos["rewards"], env=env,
                           algorithm_name="scripted waypoint demonstrator", author="oppo-sb",
                           description=f"Scripted {task} demonstrations (oppo_sb.envs.demos): "
                                       f"{json.dumps(summary)}")
    if checkpoint is not None:
        Path(checkpoint).unlink(missing_ok=True)
    return dataset, summary

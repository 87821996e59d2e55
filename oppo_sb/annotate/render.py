"""Pictures of dataset segments: the robot posed from each observation, rendered offscreen.

Gymnasium's MuJoCo locomotion observations (Hopper, Walker2d, HalfCheetah, and any env
whose observation is ``qpos[k:]`` then ``qvel`` with the first k root positions left out)
hold the whole pose except those root coordinates; they are integrated from the root
velocities (``qvel[:k] * dt``) so forward progress shows against the floor. Rendering is
headless: ``MUJOCO_GL=egl`` (Debian's libegl1 + libegl-mesa0) unless the caller chose
another backend (``osmesa``: libosmesa6) before MuJoCo was imported. Datasets that cannot
be posed this way are shown as curves instead (:func:`why_not_renderable` says why).
"""

from __future__ import annotations

import os
import struct
import sys
import zlib
from typing import Any

import numpy as np

from oppo_sb.data import TrajectoryDataset

if "mujoco" not in sys.modules:  # the GL backend is fixed when MuJoCo is first imported
    os.environ.setdefault("MUJOCO_GL", "egl")

WIDTH, HEIGHT = 240, 180


def _mujoco_env(dataset: TrajectoryDataset) -> Any:
    """The dataset's environment (unwrapped), or a reason string why there is none."""
    spec = dataset.env_spec
    if spec is None:
        return "the dataset records no environment"
    import gymnasium as gym

    try:
        env = gym.make(spec).unwrapped
    except Exception as exc:  # any env that cannot be built here is shown as curves
        return f"its environment {getattr(spec, 'id', spec)} cannot be made here ({exc})"
    if not (hasattr(env, "model") and hasattr(env, "data")):
        env.close()
        return f"{spec.id} is not a MuJoCo environment"
    return env


def pose_layout(env: Any, obs_dim: int) -> int | None:
    """How many leading root positions the observation leaves out (0-2), or None when the
    observation is not ``qpos[k:] + qvel``."""
    nq, nv = env.model.nq, env.model.nv
    skip = 1 if getattr(env, "_exclude_current_positions_from_observation", False) else 0
    if env.__class__.__name__.startswith(("Ant", "Humanoid", "Swimmer")) and skip:
        skip = 2  # these leave out x and y
    return skip if obs_dim == nq - skip + nv else None


def why_not_renderable(dataset: TrajectoryDataset) -> str | None:
    """None when :class:`SegmentRenderer` can draw this dataset, else the reason."""
    env = _mujoco_env(dataset)
    if isinstance(env, str):
        return env
    try:
        if pose_layout(env, dataset.obs_dim) is None:
            return (f"{dataset.env_spec.id}'s observations ({dataset.obs_dim} numbers) do not "
                    "hold the pose as qpos then qvel")
    finally:
        env.close()
    return None


class SegmentRenderer:
    """Frames of dataset segments. Make and use it in one thread (its GL context is that
    thread's)."""

    def __init__(self, dataset: TrajectoryDataset, width: int = WIDTH,
                 height: int = HEIGHT) -> None:
        import mujoco

        env = _mujoco_env(dataset)
        if isinstance(env, str):
            raise ValueError(env)
        layout = pose_layout(env, dataset.obs_dim)
        if layout is None:
            env.close()
            raise ValueError("observations do not hold the pose")
        self.dataset, self.env, self.skip = dataset, env, layout
        self.model, self.data = env.model, mujoco.MjData(env.model)
        try:
            self.renderer = mujoco.Renderer(self.model, height, width)
        except Exception as exc:
            env.close()
            raise RuntimeError(
                f"no headless OpenGL for MuJoCo with MUJOCO_GL={os.environ.get('MUJOCO_GL')} "
                f"({exc}); install Debian's libegl1 libegl-mesa0 (egl) or libosmesa6 and set "
                "MUJOCO_GL=osmesa") from None
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0  # a fifth of the cost with llvmpipe
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.camera = mujoco.MjvCamera()
        config = dict(getattr(getattr(env, "mujoco_renderer", None), "default_cam_config",
                              None) or {})
        self.camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        self.camera.trackbodyid = int(config.get("trackbodyid", 1))
        self.camera.distance = float(config.get("distance", 3.0))
        self.camera.elevation = float(config.get("elevation", -20.0))
        self.camera.azimuth = float(config.get("azimuth", 90.0))
        self._mujoco = mujoco

    def frames(self, position: int, start: int, length: int) -> np.ndarray:
        """(length, H, W, 3) uint8 pictures of episode ``position``'s steps from ``start``."""
        d = self.dataset
        first = d.offsets[position] + start
        obs = d.observations[first:first + length].astype(np.float64)
        nq, skip = self.model.nq, self.skip
        qpos_rest, qvel = obs[:, :nq - skip], obs[:, nq - skip:]
        root = np.cumsum(qvel[:, :skip], axis=0) * self.env.dt
        out = []
        for t in range(length):
            self.data.qpos[:skip] = root[t]
            self.data.qpos[skip:] = qpos_rest[t]
            self.data.qvel[:] = qvel[t]
            self._mujoco.mj_forward(self.model, self.data)
            self.renderer.update_scene(self.data, camera=self.camera)
            out.append(self.renderer.render())
        return np.stack(out)

    def close(self) -> None:
        self.renderer.close()
        self.env.close()


def png(rgb: np.ndarray) -> bytes:
    """An (H, W, 3) uint8 image as PNG bytes (no imaging library needed)."""
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1)

    def chunk(tag: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + tag + body + struct.pack(
            ">I", zlib.crc32(tag + body))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(raw.tobytes(), 3)) + chunk(b"IEND", b""))


def filmstrip(frames: np.ndarray) -> bytes:
    """Frames stacked top to bottom in one PNG (the page shows one band at a time)."""
    return png(frames.reshape(-1, *frames.shape[2:]))


def value_ranges(dataset: TrajectoryDataset) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The 1st and 99th percentile of each state and action dimension: the curves' scale."""
    return {name: (np.percentile(values, 1, axis=0), np.percentile(values, 99, axis=0))
            for name, values in (("states", dataset.observations),
                                 ("actions", dataset.actions))}


def curves(dataset: TrajectoryDataset, ranges: dict[str, tuple[np.ndarray, np.ndarray]],
           position: int, start: int, length: int) -> dict[str, list[list[float]]]:
    """A segment's states and actions, each dimension scaled to [0, 1] by ``ranges``
    (:func:`value_ranges`), for datasets that cannot be rendered:
    {"states": [dim][t], "actions": [dim][t]}."""
    first = dataset.offsets[position] + start
    out = {}
    for name, values in (("states", dataset.observations), ("actions", dataset.actions)):
        low, high = ranges[name]
        part = (values[first:first + length] - low) / np.maximum(high - low, 1e-8)
        out[name] = np.round(np.clip(part, 0, 1), 4).T.tolist()
    return out

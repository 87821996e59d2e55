"""Model files: a zip with a JSON ``data`` entry and safetensors weights; never pickle.

Entries: ``data`` (JSON: format version, config, spaces, normalisation, counters),
``weights.safetensors`` (networks and z*), ``optimizer.safetensors`` (AdamW moments and RNG
state, so a run can continue). Files are written to a temporary name and renamed, so a
crash never leaves a half-written model.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
import zlib
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from oppo_sb.errors import OPPOError

FORMAT_VERSION = 1
ENTRIES = ("data", "weights.safetensors", "optimizer.safetensors")
KINDS = {"oppo": "OPPO.load", "reward_model": "RewardModel.load"}
"""What a file holds (the ``kind`` field of ``data``) -> the call that reads it."""


def model_path(path: str | os.PathLike[str]) -> Path:
    """SB3's convention: a path without a suffix gets ``.zip``."""
    target = Path(path)
    return target if target.suffix else target.with_suffix(".zip")


def write_model(path: str | os.PathLike[str], data: dict[str, Any],
                weights: dict[str, torch.Tensor], optimizer: dict[str, torch.Tensor],
                kind: str = "oppo") -> Path:
    target = model_path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    header = {"format_version": FORMAT_VERSION, "kind": kind, **data}
    payload = {"data": json.dumps(header, indent=2).encode(),
               "weights.safetensors": save_tensors(_contiguous(weights)),
               "optimizer.safetensors": save_tensors(_contiguous(optimizer))}
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as zf:
            for name, blob in payload.items():
                zf.writestr(name, blob)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def read_model(path: str | os.PathLike[str], kind: str = "oppo"
               ) -> tuple[dict[str, Any], dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    source = Path(path)
    if not source.exists() and model_path(source).exists():
        source = model_path(source)
    if not source.is_file():
        raise OPPOError(f"model file {source} does not exist")
    try:
        with zipfile.ZipFile(source) as zf:
            names = set(zf.namelist())
            missing = [e for e in ENTRIES if e not in names]
            if missing:
                raise OPPOError(f"{source} is not an oppo-sb model file (missing "
                                f"{', '.join(missing)})")
            blobs = {e: zf.read(e) for e in ENTRIES}  # checks each entry's CRC
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
        raise OPPOError(f"{source} is corrupt or truncated ({exc}); re-save or re-download "
                        "the model") from None
    try:
        data = json.loads(blobs["data"])
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise OPPOError(f"{source} has an unreadable data entry; the file is corrupt") from None
    version = data.get("format_version") if isinstance(data, dict) else None
    if version != FORMAT_VERSION:
        raise OPPOError(f"{source} uses model format version {version!r}; this oppo-sb reads "
                        f"version {FORMAT_VERSION}: load it with the oppo-sb that wrote it")
    found = data.get("kind", "oppo")
    if found != kind:
        reader = KINDS.get(found)
        hint = f"; read it with {reader}" if reader else ""
        raise OPPOError(f"{source} holds a {found!r} model, not {kind!r}{hint}")
    try:
        weights = load_tensors(blobs["weights.safetensors"])
        optimizer = load_tensors(blobs["optimizer.safetensors"])
    except Exception as exc:  # safetensors raises its own error types for bad headers
        raise OPPOError(f"{source} has corrupt weights ({type(exc).__name__}); the file "
                        "is damaged") from None
    return data, weights, optimizer


def _contiguous(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in tensors.items()}


def _floats(values: np.ndarray) -> list[float | str]:
    return [float(v) if np.isfinite(v) else str(float(v)) for v in values.reshape(-1)]


def box_to_json(space: gym.spaces.Space[Any]) -> dict[str, Any]:
    if not isinstance(space, gym.spaces.Box):
        raise OPPOError(f"OPPO needs Box spaces, got {space}")
    return {"type": "Box", "shape": list(space.shape), "dtype": str(space.dtype),
            "low": _floats(space.low), "high": _floats(space.high)}


def box_from_json(data: dict[str, Any]) -> gym.spaces.Box:
    if data.get("type") != "Box":
        raise OPPOError(f"unsupported space in model file: {data.get('type')!r}")
    shape, dtype = tuple(data["shape"]), np.dtype(data["dtype"])
    low = np.array([float(v) for v in data["low"]], dtype=dtype).reshape(shape)
    high = np.array([float(v) for v in data["high"]], dtype=dtype).reshape(shape)
    return gym.spaces.Box(low, high, shape, dtype=dtype.type)

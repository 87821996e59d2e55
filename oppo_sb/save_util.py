"""Model files: a zip with a JSON ``data`` entry and safetensors weights; never pickle. A class
declares its ``data`` entries once (a tuple of :class:`Field`), read and written by this module.

Entries: ``data`` (JSON: format version, config, spaces, normalisation, counters),
``weights.safetensors`` (networks and z*), ``optimizer.safetensors`` (AdamW moments and RNG
state, so a run can continue). Files are written to a temporary name and renamed, so a
crash never leaves a half-written model. As in SB3, a model can also go to and come from an
open binary file object (``io.BytesIO``, a file opened with ``"wb"`` / ``"rb"``): the zip is
then written into it in one call, and read from it as it stands.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, BinaryIO

import gymnasium as gym
import numpy as np
import torch
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from oppo_sb.errors import OPPOError

FORMAT_VERSION = 1
ENTRIES = ("data", "weights.safetensors", "optimizer.safetensors")
MODEL_KINDS = {"oppo": "OPPO.load", "reward_model": "RewardModel.load"}
"""What a file holds (the ``kind`` field of ``data``) -> the call that reads it."""


ModelTarget = str | os.PathLike[str] | IO[bytes]
"""Where a model file goes or comes from: a path, or an open binary file object."""


def model_path(path: str | os.PathLike[str]) -> Path:
    """SB3's convention: a path without a suffix gets ``.zip``."""
    target = Path(path)
    return target if target.suffix else target.with_suffix(".zip")


def write_model(path: ModelTarget, data: dict[str, Any],
                weights: dict[str, torch.Tensor], optimizer: dict[str, torch.Tensor],
                kind: str = "oppo") -> Path | None:
    """The model file at ``path`` (returned), or written into an open file object (None)."""
    header = {"format_version": FORMAT_VERSION, "kind": kind, **data}
    payload = {"data": json.dumps(header, indent=2).encode(),
               "weights.safetensors": save_tensors(_contiguous(weights)),
               "optimizer.safetensors": save_tensors(_contiguous(optimizer))}
    if isinstance(path, str | os.PathLike):
        return atomic_zip(model_path(path), payload)
    _write_zip(path, payload)
    return None


# ----------------------------------------------------------------- writing and reading files
def check_output(path: str | os.PathLike[str], option: str = "-o", folder: bool = False) -> Path:
    """Refuse an output path that cannot be written, before any work is done: its nearest
    existing parent must be a writable folder, and a file target must not be a folder."""
    target = Path(path)
    if target.is_dir() and not folder:
        raise OPPOError(f"{option} {target} is a folder; give a file name (e.g. "
                        f"{target / 'out.zip'})")
    if target.exists() and not target.is_dir() and folder:
        raise OPPOError(f"{option} {target} is a file; give a folder name or a .zip path")
    parent = target.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise OPPOError(f"{option} {target}: cannot write in {parent}; choose a writable folder")
    return target


def atomic_write(target: Path, write: Callable[[BinaryIO], None]) -> Path:
    """Write a file through ``write(fh)`` under a temporary name, then rename it into place:
    the target appears whole or not at all, and a failure leaves no temporary file."""
    check_output(target, option="output")
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp's 0600 would hide the file from others
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def atomic_bytes(target: Path, blob: bytes) -> Path:
    """``blob`` written to ``target`` with :func:`atomic_write`."""

    def write(fh: BinaryIO) -> None:
        fh.write(blob)

    return atomic_write(target, write)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _write_zip(fh: IO[bytes], entries: dict[str, bytes]) -> None:
    """A zip of ``entries`` (name -> bytes) written into ``fh``."""
    with zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, blob in entries.items():
            zf.writestr(name, blob)


def atomic_zip(target: Path, entries: dict[str, bytes]) -> Path:
    """A zip of ``entries`` (name -> bytes) written with :func:`atomic_write`."""
    return atomic_write(target, lambda fh: _write_zip(fh, entries))


def atomic_folder(target: Path, files: dict[str, bytes]) -> Path:
    """A folder of ``files`` built under a temporary name and renamed into place. An existing
    folder is moved aside first and deleted only once the new one is in place, so a failure
    at any point leaves the old folder as it was."""
    check_output(target, option="output", folder=True)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"))
    tmp.chmod(0o777 & ~_umask())
    old = None
    try:
        for name, blob in files.items():
            (tmp / name).write_bytes(blob)
        if target.exists():
            old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.",
                                        suffix=".old"))
            os.replace(target, old)
        os.replace(tmp, target)
    except BaseException:
        if old is not None and not target.exists():
            os.replace(old, target)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if old is not None and old.exists():
            shutil.rmtree(old, ignore_errors=True)
    return target


MAX_JSON_BYTES = 64 << 20
MAX_JSON_DEPTH = 32
_JSON_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"')


def read_json(blob: bytes, what: str) -> Any:
    """Parse JSON from a file of unknown origin: at most 64 MiB and 32 levels of nesting,
    so no input can exhaust memory or the parser's recursion."""
    if len(blob) > MAX_JSON_BYTES:
        raise OPPOError(f"{what} holds {len(blob) >> 20} MiB of JSON (at most "
                        f"{MAX_JSON_BYTES >> 20} MiB); it is not a file oppo-sb wrote")
    brackets = np.frombuffer(_JSON_STRING.sub(b"", blob), dtype=np.uint8)
    depth = np.cumsum(np.isin(brackets, (91, 123)).astype(np.int64)
                      - np.isin(brackets, (93, 125)))
    if len(depth) and depth.max() > MAX_JSON_DEPTH:
        raise OPPOError(f"{what} nests JSON {int(depth.max())} levels deep (at most "
                        f"{MAX_JSON_DEPTH}); it is not a file oppo-sb wrote")
    try:
        return json.loads(blob)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        reason = str(exc).splitlines()[0][:80]
        raise OPPOError(f"{what} is not valid JSON ({reason}); the file is damaged") from None


def model_source(path: ModelTarget) -> Path | str:
    """What messages call a model file: its path (``.zip`` added where only that exists), or
    a file object's name."""
    if not isinstance(path, str | os.PathLike):
        name = getattr(path, "name", None)
        return f"the model file object{f' {name}' if isinstance(name, str) else ''}"
    source = Path(path)
    return model_path(source) if not source.exists() and model_path(source).exists() \
        else source


def read_model(path: ModelTarget, kind: str = "oppo"
               ) -> tuple[dict[str, Any], dict[str, torch.Tensor], dict[str, torch.Tensor],
                          Path | str]:
    """(data, weights, optimizer tensors, what messages call the file)."""
    source = model_source(path)
    if isinstance(source, Path) and not source.is_file():
        raise OPPOError(f"model file {source} does not exist")
    try:
        with zipfile.ZipFile(source if isinstance(source, Path) else path) as zf:
            names = set(zf.namelist())
            missing = [e for e in ENTRIES if e not in names]
            if missing and "policy.pth" in names:
                raise OPPOError(f"{source} is a stable-baselines3 model file (policy.pth), not "
                                "an oppo-sb one; load it with its own class (PPO.load, ...)")
            if missing:
                raise OPPOError(f"{source} is not an oppo-sb model file (missing "
                                f"{', '.join(missing)})")
            blobs = {e: zf.read(e) for e in ENTRIES}  # checks each entry's CRC
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
        raise OPPOError(f"{source} is corrupt or truncated ({exc}); re-save or re-download "
                        "the model") from None
    data = read_json(blobs["data"], f"{source} (its data entry)")
    version = data.get("format_version") if isinstance(data, dict) else None
    if version != FORMAT_VERSION:
        raise OPPOError(f"{source} uses model format version {version!r}; this oppo-sb reads "
                        f"version {FORMAT_VERSION}: load it with the oppo-sb that wrote it")
    found = data.get("kind", "oppo")
    if found != kind:
        reader = MODEL_KINDS.get(found) if isinstance(found, str) else None
        hint = f"; read it with {reader}" if reader else ""
        raise OPPOError(f"{source} holds a {found!r} model, not {kind!r}{hint}")
    try:
        weights = load_tensors(blobs["weights.safetensors"])
        optimizer = load_tensors(blobs["optimizer.safetensors"])
    except Exception as exc:  # safetensors raises its own error types for bad headers
        raise OPPOError(f"{source} has corrupt weights ({type(exc).__name__}); the file "
                        "is damaged") from None
    return data, weights, optimizer, source


class ModelData:
    """The ``data`` entry of a model file, read field by field against the format: a field
    of the wrong type, size or range is one line naming it, before anything uses it."""

    def __init__(self, data: dict[str, Any], source: Path | str) -> None:
        self.data, self.source = data, source

    def _value(self, key: str) -> Any:
        if key not in self.data:
            raise OPPOError(f"{self.source} lacks the field {key!r}; it is not a model file of "
                            "this oppo-sb")
        return self.data[key]

    def _bad(self, key: str, expected: str) -> OPPOError:
        shown = repr(self.data.get(key))
        shown = shown if len(shown) <= 40 else shown[:37] + "..."
        return OPPOError(f"{self.source}: field {key} must be {expected}, not {shown}; the "
                         "file is damaged or was not written by oppo-sb")

    def integer(self, key: str, high: int = 2**63 - 1) -> int:
        value = self._value(key)
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= high:
            raise self._bad(key, f"a whole number in [0, {high}]")
        return value

    def flag(self, key: str) -> bool:
        value = self._value(key)
        if not isinstance(value, bool):
            raise self._bad(key, "true or false")
        return value

    def text(self, key: str, choices: tuple[str, ...] | None = None) -> str | None:
        """A string or null (None when the field is absent too)."""
        value = self.data.get(key)
        if value is not None and (not isinstance(value, str)
                                  or (choices is not None and value not in choices)):
            raise self._bad(key, "null or " + (" / ".join(choices) if choices else "a string"))
        return value

    def mapping(self, key: str) -> dict[str, Any]:
        value = self._value(key)
        if not isinstance(value, dict):
            raise self._bad(key, "a JSON object")
        return value

    def numbers(self, key: str, size: int | None, positive: bool = False) -> np.ndarray:
        """A list of ``size`` finite numbers (> 0 with ``positive``) as float32."""
        value = self._value(key)
        ok = isinstance(value, list) and (size is None or len(value) == size) and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        array = np.asarray(value, dtype=np.float64) if ok else np.zeros(0)
        if not ok or not np.isfinite(array).all() or (positive and (array <= 0).any()):
            count = "" if size is None else f"{size} "
            raise self._bad(key, f"a list of {count}finite {'positive ' if positive else ''}"
                            "numbers")
        return array.astype(np.float32)

    def widths(self, key: str) -> list[int]:
        value = self._value(key)
        if not isinstance(value, list) or not all(
                isinstance(h, int) and not isinstance(h, bool) and 0 < h < 2**16 for h in value):
            raise self._bad(key, "a list of layer widths")
        return value

    def box(self, key: str) -> gym.spaces.Box:
        try:
            return box_from_json(self.mapping(key))
        except ValueError as exc:
            raise self._bad(key, str(exc)) from None

    def space(self, key: str) -> gym.spaces.Space[Any] | None:
        """A structured observation space as :func:`space_to_json` writes it, or null (also
        when the field is absent: files written before it existed)."""
        value = self.data.get(key)
        try:
            return None if value is None else space_from_json(value)
        except ValueError:
            raise self._bad(key, "null or a space (Box, Discrete, Dict or Tuple) as oppo-sb "
                            "writes it") from None


@dataclass(frozen=True)
class Field:
    """One entry of a model file's ``data``: a class declares its entries once and both
    :func:`dump_fields` (save) and :func:`read_fields` (load) follow the declaration.

    ``kind`` is the form written and checked on reading: ``integer``, ``seed``, ``dim``,
    ``flag``, ``text``, ``precision``, ``mapping``, ``box`` (a Box space), ``space`` (a
    structured observation space or null), ``config``
    (OPPOConfig), ``numbers`` / ``positive`` (``size`` names the field giving the length),
    ``pair`` (two numbers or null), ``widths`` (layer sizes), ``rng`` (a numpy Generator's
    state). ``attr`` is the attribute it comes from (default: ``name``)."""

    name: str
    kind: str
    attr: str = ""
    size: str = ""

    @property
    def attribute(self) -> str:
        return self.attr or self.name


def dump_fields(obj: Any, declared: tuple[Field, ...]) -> dict[str, Any]:
    """The ``data`` entries of ``obj`` as JSON values."""
    out: dict[str, Any] = {}
    for f in declared:
        value = getattr(obj, f.attribute)
        if f.kind == "box":
            value = box_to_json(value)
        elif f.kind == "space":
            value = None if value is None else space_to_json(value)
        elif f.kind == "config":
            value = value.to_dict()
        elif f.kind in ("numbers", "positive"):
            value = np.asarray(value).tolist()
        elif f.kind in ("pair", "widths"):
            value = None if value is None else list(value)
        elif f.kind == "rng":
            value = value.bit_generator.state
        out[f.name] = value
    return out


def read_fields(data: dict[str, Any], declared: tuple[Field, ...], source: Path | str
                ) -> dict[str, Any]:
    """Each declared entry read and checked, in order (a ``size`` refers to an earlier one)."""
    from oppo_sb.config import OPPOConfig

    reader = ModelData(data, source)
    values: dict[str, Any] = {}
    simple: dict[str, Callable[[str], Any]] = {
        "integer": reader.integer, "flag": reader.flag, "text": reader.text,
        "seed": lambda n: reader.integer(n, 2**32 - 1), "dim": lambda n: reader.integer(n, 2**20),
        "precision": lambda n: reader.text(n, ("fp32", "bf16")), "box": reader.box,
        "space": reader.space, "widths": reader.widths}
    for f in declared:
        if f.kind in ("numbers", "positive"):
            sized = values[f.size]
            size = int(np.prod(sized.shape)) if isinstance(sized, gym.spaces.Box) else sized
            value: Any = reader.numbers(f.name, size, positive=f.kind == "positive")
        elif f.kind == "pair":
            value = None if data.get(f.name) is None else tuple(
                float(v) for v in reader.numbers(f.name, 2))
        elif f.kind == "config":
            value = OPPOConfig.from_dict(reader.mapping(f.name))
        elif f.kind in ("mapping", "rng"):
            value = reader.mapping(f.name)
        else:
            value = simple[f.kind](f.name)
        values[f.name] = value
    return values


def read_declared(path: ModelTarget, declared: tuple[Field, ...],
                  kind: str = "oppo", on_data: Callable[[dict[str, Any]], None] | None = None
                  ) -> tuple[dict[str, Any], dict[str, torch.Tensor],
                             dict[str, torch.Tensor], Path | str]:
    """A model file read and checked against a class's declaration: (its fields' values,
    finite weights, optimizer tensors, the file's path). ``on_data`` sees the file's data
    entry as read, before any field is checked."""
    data, weights, optimizer, source = read_model(path, kind)
    if on_data is not None:
        on_data(data)
    check_finite(weights, source)
    return read_fields(data, declared, source), weights, optimizer, source


def apply_fields(obj: Any, values: dict[str, Any], declared: tuple[Field, ...],
                 skip: tuple[str, ...] = ()) -> None:
    """Set what :func:`read_fields` returned on ``obj`` (``skip``: given to its constructor).
    A numpy state that numpy refuses raises ValueError."""
    for f in declared:
        if f.name in skip:
            continue
        if f.kind == "rng":
            getattr(obj, f.attribute).bit_generator.state = values[f.name]
        else:
            setattr(obj, f.attribute, values[f.name])


def check_finite(tensors: dict[str, torch.Tensor], source: Path | str) -> None:
    """Refuse weights holding NaN or inf: a model built from them would act NaN silently."""
    for name, tensor in tensors.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise OPPOError(f"{source}: weight {name} holds NaN or inf; the model diverged or "
                            "the file is damaged: retrain or use an earlier checkpoint")


def _contiguous(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in tensors.items()}


def _floats(values: np.ndarray) -> list[float | str]:
    return [float(v) if np.isfinite(v) else str(float(v)) for v in values.reshape(-1)]


def box_to_json(space: gym.spaces.Space[Any]) -> dict[str, Any]:
    if not isinstance(space, gym.spaces.Box):
        raise OPPOError(f"OPPO needs Box spaces, got {space}")
    bounds = ((lambda v: v.reshape(-1).tolist()) if space.dtype.kind in "biu" else _floats)
    return {"type": "Box", "shape": list(space.shape), "dtype": str(space.dtype),
            "low": bounds(space.low), "high": bounds(space.high)}


FLOAT_DTYPES = ("float32", "float64")
OBSERVATION_DTYPES = (*FLOAT_DTYPES, "float16", "bool", "int8", "int16", "int32", "int64",
                      "uint8", "uint16", "uint32", "uint64")
"""What a model's action and flat observation Box may hold; an env's own observation space
(:func:`space_to_json`) may hold any of the second."""


def box_from_json(space: dict[str, Any], dtypes: tuple[str, ...] = FLOAT_DTYPES
                  ) -> gym.spaces.Box:
    """The Box :func:`box_to_json` wrote; ValueError saying what was expected otherwise."""
    shape, dtype = space.get("shape"), space.get("dtype")
    if space.get("type") != "Box" or not isinstance(shape, list) or not all(
            isinstance(n, int) and not isinstance(n, bool) and 0 < n < 2**20 for n in shape) \
            or dtype not in dtypes:
        raise ValueError(f"a Box space (type Box, a shape of positive sizes, dtype "
                         f"{' or '.join(dtypes)})")
    size = int(np.prod(shape))
    exact = np.dtype(dtype).kind in "biu"
    bounds = []
    for end in ("low", "high"):
        values = space.get(end)
        if not isinstance(values, list) or len(values) != size or not all(
                (isinstance(v, int) and not isinstance(v, bool)) if exact else
                ((isinstance(v, int | float) and not isinstance(v, bool) and v == v)
                 or v in ("inf", "-inf")) for v in values):
            raise ValueError(f"a Box space whose {end} holds {size} numbers")
        try:
            bounds.append(np.array(values if exact else [float(v) for v in values],
                                   dtype=dtype).reshape(shape))
        except OverflowError:
            raise ValueError(f"a Box space whose {end} fits {dtype}") from None
    if (bounds[0] > bounds[1]).any():
        raise ValueError("a Box space with low <= high")
    return gym.spaces.Box(bounds[0], bounds[1], tuple(shape), dtype=np.dtype(dtype).type)


def space_to_json(space: gym.spaces.Space[Any]) -> dict[str, Any]:
    """A Box, Discrete, Dict or Tuple space as JSON."""
    if isinstance(space, gym.spaces.Box):
        return box_to_json(space)
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, gym.spaces.Dict):
        return {"type": "Dict", "spaces": [[k, space_to_json(s)] for k, s in space.spaces.items()]}
    if isinstance(space, gym.spaces.Tuple):
        return {"type": "Tuple", "spaces": [space_to_json(s) for s in space.spaces]}
    raise OPPOError(f"cannot store the space {space}; OPPO reads Box, Discrete, Dict and Tuple")


def space_from_json(value: Any) -> gym.spaces.Space[Any]:
    """The space :func:`space_to_json` wrote (keys keep their written order); ValueError
    for anything else."""
    kind = value.get("type") if isinstance(value, dict) else None
    if kind == "Box":
        return box_from_json(value, OBSERVATION_DTYPES)
    if kind == "Discrete":
        n, start = value.get("n"), value.get("start")
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (n, start)) \
                or not 0 < n < 2**20 or abs(start) >= 2**62:
            raise ValueError("a Discrete space")
        return gym.spaces.Discrete(n, start=start)
    spaces = value.get("spaces") if isinstance(value, dict) else None
    if kind == "Dict" and isinstance(spaces, list) and spaces and all(
            isinstance(p, list) and len(p) == 2 and isinstance(p[0], str) for p in spaces) \
            and len({p[0] for p in spaces}) == len(spaces):
        space = gym.spaces.Dict()
        for key, sub in spaces:  # set one by one: the constructor would sort the keys
            space.spaces[key] = space_from_json(sub)
        return space
    if kind == "Tuple" and isinstance(spaces, list) and spaces:
        return gym.spaces.Tuple([space_from_json(s) for s in spaces])
    raise ValueError("a space")

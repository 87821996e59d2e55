"""Where the model runs and in which precision: the choices made per machine."""

from __future__ import annotations

import functools
import platform
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path

import torch

from oppo_sb.errors import OPPOError

PRECISIONS = ("auto", "fp32", "bf16")


def resolve_device(name: str | torch.device) -> torch.device:
    """``"auto"`` is CUDA where present, else the CPU; a device that is not here is one line."""
    if isinstance(name, torch.device):
        name = str(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise OPPOError(f"unknown device {name!r}; use 'cpu', 'cuda', 'cuda:N' or 'auto'"
                        ) from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise OPPOError(f"device {name!r}: this machine has no CUDA GPU that torch can "
                            "use; use device='cpu' or 'auto'")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise OPPOError(f"device {name!r}: only {torch.cuda.device_count()} CUDA "
                            "device(s) here")
    elif device.type != "cpu":
        raise OPPOError(f"device {name!r} is not supported; use 'cpu', 'cuda' or 'auto'")
    return device


@functools.cache
def _cpuinfo() -> dict[str, str]:
    """The first processor's fields in /proc/cpuinfo (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            break
        key, _, value = line.partition(":")
        fields[key.strip()] = value.strip()
    return fields


def _cpu_flags() -> frozenset[str]:
    return frozenset(_cpuinfo().get("flags", "").split())


_ISA = (("avx2", "AVX2"), ("avx512f", "AVX-512"), ("avx512_bf16", "AVX512-BF16"),
        ("amx_bf16", "AMX"))


def cpu_description() -> str:
    """The CPU as figures should name it: model, family and the vector and matrix units that
    decide its speed here, e.g. ``"AMD EPYC (CPU family 25; AVX2, AVX-512, AVX512-BF16)"``."""
    info = _cpuinfo()
    model = info.get("model name") or platform.processor() or platform.machine()
    flags = _cpu_flags()
    units = [name for flag, name in _ISA if flag in flags]
    details = ([f"CPU family {info['cpu family']}"] if "cpu family" in info else []) + \
        ([", ".join(units)] if units else [])
    return f"{model} ({'; '.join(details)})" if details else model


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` multiplies bf16 matrices in hardware: AMX or AVX512-BF16 on a CPU,
    compute capability 8.0 or newer on a CUDA GPU. Elsewhere bf16 is emulated and slower
    than fp32."""
    if device.type == "cuda":
        return torch.cuda.get_device_capability(device)[0] >= 8
    return bool({"amx_bf16", "avx512_bf16"} & _cpu_flags())


def resolve_precision(name: str, device: torch.device) -> str:
    """``"auto"`` is bf16 where the device has it in hardware, else fp32."""
    if name not in PRECISIONS:
        raise OPPOError(f"precision must be one of {', '.join(PRECISIONS)}, got {name!r}")
    if name == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    if name == "bf16" and not native_bf16(device):
        what = "this GPU (compute capability < 8.0)" if device.type == "cuda" else \
            "this CPU (no AMX or AVX512-BF16)"
        raise OPPOError(f"precision='bf16': {what} has no bf16 arithmetic; use "
                        "precision='auto' (fp32 here)")
    return name


BF16_ACTING_MIN_WORK = 4e6
"""Below this batch x tokens x width^2, ``precision="auto"`` acts in fp32 on a CPU even where it
trains in bf16: there bf16's casts cost more than its faster products save. Measured on an
AVX512-BF16 CPU (2-core AMD EPYC, Zen 5, 2 threads, ``benchmarks/SPEED.md``): at width 128
and 59 tokens fp32 acted in 0.65 against 0.85 ms at batch 1 and level at batch 4, bf16 ahead
from batch 6; at width 64 level at batch 16, bf16 ahead at 64."""


def acting_precision(precision: str, device: torch.device, batch: int, tokens: int,
                     width: int) -> str:
    """The precision ``predict`` computes a batch in under ``precision="auto"``: bf16 only
    where it is faster, which on a CPU takes products of at least
    :data:`BF16_ACTING_MIN_WORK` (a GPU keeps bf16)."""
    if precision == "bf16" and device.type == "cpu" \
            and batch * tokens * width * width < BF16_ACTING_MIN_WORK:
        return "fp32"
    return precision


def autocast(device: torch.device, precision: str) -> AbstractContextManager[None]:
    """bf16 autocast for ``precision == "bf16"`` (weights and optimiser state stay fp32); in
    fp32 nothing at all (a disabled ``torch.autocast`` still costs tens of microseconds per
    ``predict``)."""
    if precision != "bf16":
        return nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


__all__ = ["BF16_ACTING_MIN_WORK", "PRECISIONS", "acting_precision", "autocast", "cpu_description",
           "native_bf16", "resolve_device", "resolve_precision"]


def system_info(device: torch.device | None = None) -> dict[str, str]:
    """Versions and hardware as a model file records them (``OPPO.load(...,
    print_system_info=True)`` prints the saved and the current ones, as SB3 does)."""
    import gymnasium
    import numpy
    import stable_baselines3

    from oppo_sb import __version__

    gpu = torch.cuda.get_device_name(device) if device is not None and device.type == "cuda" \
        else "none"
    return {"OS": platform.platform(), "Python": platform.python_version(),
            "oppo-sb": __version__, "PyTorch": torch.__version__, "NumPy": numpy.__version__,
            "Gymnasium": gymnasium.__version__, "Stable-Baselines3": stable_baselines3.__version__,
            "CPU": cpu_description(), "GPU": gpu}

"""The single configuration object of OPPO; the model file, CLI and benchmark YAMLs speak it."""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from oppo_sb.errors import OPPOError

NON_NEGATIVE = ("warmup_steps",)
"""Integer fields where 0 is allowed (every other integer field must be positive)."""


@dataclass(frozen=True)
class OPPOConfig:
    """Hyperparameters of OPPO. Defaults follow the paper's appendix (Kang et al., 2023),
    except ``alpha``: the appendix says 0.5, the public reference code 0.1, and 0.1 scored
    as well on locally built hopper-medium and better on hopper-medium-replay, on two builds
    of each (``benchmarks/RESULTS.md`` table e, ``benchmarks/RESULTS-xeon.md``; elsewhere
    level, except walker2d-medium, where 0.5 led at 2,000 steps). At 10,000 steps on
    walker2d-medium, three seeds each, 0.05, 0.1 and 0.5 are not told apart (the seed
    spreads of ``RESULTS-xeon.md``'s table e overlap, 0.5 highest on the mean), nor, at
    30,000 steps on hopper-medium-replay, three seeds each, are they (``cpu`` preset, Zen 3
    / Zen 4 EPYC, ``benchmarks/RESULTS-epyc3.md`` table e: 0.05 17.3 +- 3.4, 0.1
    18.3 +- 4.0, 0.5 18.6 +- 3.8). With no measured winner, 0.1 stays: level with the
    appendix's 0.5 on the mean at the long budget and ahead of it at 2,000 steps.
    The code's ``z_dim=8`` did not beat 16.
    Setting ``alpha=0`` gives the paper's "OPPO-a" ablation: the encoder gets no preference
    gradient, while ``z*`` is still learned by its own optimiser.
    """

    context_len: int = 20
    """K: steps of history the policy sees and the length of HIM training windows."""
    batch_size: int = 64
    """Trajectory windows per gradient step (HIM loss)."""
    pref_batch_size: int = 64
    """Preference pairs per gradient step (triplet loss)."""
    n_layer: int = 3
    """Transformer blocks in the encoder and in the policy."""
    embed_dim: int = 128
    """Width of the token embeddings."""
    ffn_mult: int = 4
    """Feed-forward width as a multiple of ``embed_dim``."""
    encoder_heads: int = 2
    """Attention heads of the bidirectional encoder I_theta."""
    policy_heads: int = 1
    """Attention heads of the causal policy."""
    dropout: float = 0.1
    """Dropout on embeddings, attention and feed-forward outputs."""
    activation: str = "relu"
    """Feed-forward activation: ``relu`` or ``gelu``."""
    z_dim: int = 16
    """Size of the hindsight context z and of z*."""
    alpha: float = 0.1
    """Weight of the preference (triplet) loss in the encoder/policy step; 0 is OPPO-a. Our
    step has one HIM loss over one batch of windows; the public code's step sums the HIM
    losses of two 64-window batches and adds 0.1 x the triplet loss, which is 0.05 here."""
    beta: float = 0.1
    """Weight of the norm loss (||z|| - 1)^2."""
    margin: float = 1.0
    """Triplet margin m."""
    learning_rate: float = 1e-4
    """AdamW learning rate of encoder and policy (reached after warm-up)."""
    weight_decay: float = 1e-4
    """AdamW weight decay of encoder and policy."""
    warmup_steps: int = 10_000
    """Linear learning-rate warm-up of the policy (and of the encoder, see
    ``encoder_warmup``), in gradient steps."""
    encoder_warmup: bool = True
    """Warm the encoder's learning rate up with the policy's; ``False`` keeps it at
    ``learning_rate`` from the first step, as the public code does (its scheduler wraps the
    policy's optimizer only). Kept on, measured level: hopper-medium-replay, ``cpu`` preset,
    alpha 0.05, 6,000 steps, seed 0 (2-core Xeon): normalised score 20.7 warmed, 19.7 constant;
    own-z action error 0.218 both (``benchmarks/RESULTS-xeon.md`` tables e-g)."""
    grad_clip: float = 0.25
    """Gradient-norm clip, applied to the encoder and to the policy each on its own (as the
    public code does), or to both together with ``clip_per_network=False``."""
    clip_per_network: bool = True
    """Clip each network's gradient norm separately, so a large preference gradient in the
    encoder never shrinks the policy's step. Together with ``init="gpt2"`` and alpha 0.05 it
    raised how much the policy reads z (1 - own/shuffled action error) from 0.15 to 0.46 in a
    one-seed probe on hopper-medium-replay (8000 steps, ``cpu`` preset); which of the three
    matters was not separated."""
    init: str = "gpt2"
    """Weight initialisation: ``gpt2`` (normal, std 0.02, zero biases, as the public code's
    GPT-2 / BERT networks; z's share of its context token starts level with the timestep
    embedding's) or ``torch`` (PyTorch's defaults)."""
    z_star_lr: float = 1e-3
    """AdamW learning rate of z*."""
    z_star_weight_decay: float = 1e-4
    """AdamW weight decay of z*."""
    max_timestep: int = 1000
    """Size of the timestep embedding; episodes must not be longer."""
    max_segment_len: int = 200
    """Longest preference segment the encoder accepts (memory bound, never a silent cut)."""
    normalize_states: bool = True
    """Normalise states with the dataset's mean and std (stored in the model file)."""
    pref_val_fraction: float = 0.1
    """Fraction of preference pairs held out to log z*'s preference accuracy."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value, kind = getattr(self, f.name), str(f.type)
            if kind == "bool" and not isinstance(value, bool):
                raise OPPOError(f"config field {f.name} must be true or false, got {value!r}")
            if kind == "str" and not isinstance(value, str):
                raise OPPOError(f"config field {f.name} must be a string, got {value!r}")
            if kind == "int" and (isinstance(value, bool) or not isinstance(value, int)
                                  or value < (0 if f.name in NON_NEGATIVE else 1)):
                least = "an integer >= 0" if f.name in NON_NEGATIVE else "a positive integer"
                raise OPPOError(f"config field {f.name} must be {least}, got {value!r}")
            if kind == "float" and (isinstance(value, bool) or not isinstance(value, int | float)
                                    or not math.isfinite(value) or value < 0):
                raise OPPOError(f"config field {f.name} must be a finite number >= 0, got "
                                f"{value!r}")
        if self.dropout >= 1:
            raise OPPOError(f"config field dropout must be below 1, got {self.dropout}")
        if self.pref_val_fraction >= 1:
            raise OPPOError("config field pref_val_fraction must be in [0, 1)")
        if self.learning_rate == 0:
            raise OPPOError("config field learning_rate must be above 0")
        for name, choices in (("init", ("gpt2", "torch")), ("activation", ("relu", "gelu"))):
            if getattr(self, name) not in choices:
                raise OPPOError(f"config field {name} must be {' or '.join(map(repr, choices))}"
                                f", not {getattr(self, name)!r}")
        for heads in ("encoder_heads", "policy_heads"):
            if self.embed_dim % getattr(self, heads):
                raise OPPOError(f"embed_dim ({self.embed_dim}) must be divisible by {heads}")
        if self.max_segment_len < self.context_len:
            raise OPPOError("config field max_segment_len must be >= context_len")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OPPOConfig:
        """Build a config from a mapping, rejecting unknown keys by name."""
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise OPPOError(f"unknown config field(s): {', '.join(unknown)}; "
                            f"known fields are {', '.join(known)}")
        values: dict[str, Any] = {}
        for key, value in data.items():
            default = getattr(cls, key)
            if isinstance(default, float) and isinstance(value, int) \
                    and not isinstance(value, bool):
                value = float(value)
            values[key] = value
        return cls(**values)

    def replace(self, **changes: Any) -> OPPOConfig:
        return self.from_dict({**self.to_dict(), **changes})


def read_yaml_fields(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The OPPOConfig fields of a YAML file (e.g. ``benchmarks/configs/hopper-medium.yaml``)
    as a mapping, for :meth:`OPPOConfig.from_dict`; any problem is one line."""
    import yaml

    source = Path(path)
    if not source.is_file():
        raise OPPOError(f"config file {source} does not exist")
    try:
        loaded = yaml.safe_load(source.read_bytes().decode("utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise OPPOError(f"config file {source} is not valid YAML text "
                        f"({str(exc).splitlines()[0][:80]})") from None
    if loaded is None:
        return {}
    if not isinstance(loaded, dict):
        raise OPPOError(f"config file {source} must hold a mapping of OPPOConfig fields")
    return loaded

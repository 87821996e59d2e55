"""The single configuration object of OPPO; the model file, CLI and benchmark YAMLs speak it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any

from oppo_sb.errors import OPPOError


@dataclass(frozen=True)
class OPPOConfig:
    """Hyperparameters of OPPO. Defaults follow the paper's appendix (Kang et al., 2023),
    except ``alpha``: the appendix says 0.5, the public reference code 0.1, and 0.1 scored
    as well on locally built hopper-medium and better on hopper-medium-replay, on two builds
    of each (``benchmarks/RESULTS.md`` table e, ``benchmarks/RESULTS-xeon.md``; elsewhere
    level, except walker2d-medium, where 0.5 led). The code's ``z_dim=8`` did not beat 16.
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
    """Weight of the preference (triplet) loss in the encoder/policy step; 0 is OPPO-a."""
    beta: float = 0.1
    """Weight of the norm loss (||z|| - 1)^2."""
    margin: float = 1.0
    """Triplet margin m."""
    learning_rate: float = 1e-4
    """AdamW learning rate of encoder and policy (reached after warm-up)."""
    weight_decay: float = 1e-4
    """AdamW weight decay of encoder and policy."""
    warmup_steps: int = 10_000
    """Linear learning-rate warm-up of encoder and policy, in gradient steps."""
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
        positive = ("context_len", "batch_size", "pref_batch_size", "n_layer", "embed_dim",
                    "ffn_mult", "encoder_heads", "policy_heads", "z_dim", "max_timestep",
                    "max_segment_len")
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise OPPOError(f"config field {name} must be a positive integer, got {value!r}")
        for name in ("alpha", "beta", "margin", "learning_rate", "weight_decay", "grad_clip",
                     "z_star_lr", "z_star_weight_decay", "dropout"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
                raise OPPOError(f"config field {name} must be a number >= 0, got {value!r}")
        if self.dropout >= 1:
            raise OPPOError(f"config field dropout must be below 1, got {self.dropout}")
        if not 0 <= self.pref_val_fraction < 1:
            raise OPPOError("config field pref_val_fraction must be in [0, 1)")
        if self.warmup_steps < 0:
            raise OPPOError("config field warmup_steps must be >= 0")
        if self.init not in ("gpt2", "torch"):
            raise OPPOError(f"config field init must be 'gpt2' or 'torch', not {self.init!r}")
        if not isinstance(self.clip_per_network, bool) or not isinstance(
                self.normalize_states, bool):
            raise OPPOError("config fields clip_per_network and normalize_states must be "
                            "true or false")
        if self.activation not in ("relu", "gelu"):
            raise OPPOError(f"config field activation must be 'relu' or 'gelu', not "
                            f"{self.activation!r}")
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

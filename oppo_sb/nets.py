"""Networks: one transformer that serves both the encoder I_theta and the policy pi(a | s, z).

Shapes: B batch, T steps, D embedding width, S obs size, A action size, Z context size.
Masks are boolean with True marking a real (non-padded) step.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from oppo_sb.config import OPPOConfig


class SelfAttention(nn.Module):
    def __init__(self, dim: int, n_head: int, dropout: float) -> None:
        super().__init__()
        self.n_head = n_head
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout
        self.resid_dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None,
                causal: bool) -> torch.Tensor:
        B, T, D = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.n_head, D // self.n_head).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, is_causal=causal and attn_mask is None,
            dropout_p=self.dropout if self.training else 0.0,
        )
        return self.resid_dropout(self.proj(y.transpose(1, 2).reshape(B, T, D)))


class Block(nn.Module):
    """Pre-LN transformer block."""

    def __init__(self, dim: int, n_head: int, ffn_mult: int, dropout: float,
                 activation: str) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(dim)
        self.attn = SelfAttention(dim, n_head, dropout)
        self.ln2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, ffn_mult * dim),
            nn.ReLU() if activation == "relu" else nn.GELU(),
            nn.Linear(ffn_mult * dim, dim),
            nn.Dropout(dropout),
        )

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None,
                causal: bool) -> torch.Tensor:
        x = x + self.attn(self.ln1(x), attn_mask, causal)
        return x + self.mlp(self.ln2(x))


class Transformer(nn.Module):
    """A stack of pre-LN blocks, causal or bidirectional, with an optional key-padding mask."""

    def __init__(self, dim: int, n_layer: int, n_head: int, ffn_mult: int, dropout: float,
                 activation: str, causal: bool) -> None:
        super().__init__()
        self.causal = causal
        self.blocks = nn.ModuleList(
            Block(dim, n_head, ffn_mult, dropout, activation) for _ in range(n_layer))
        self.ln_f = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, N, D) tokens; valid: (B, N) bool or None when nothing is padded."""
        attn_mask = None
        if valid is not None and not bool(valid.all()):
            n = x.shape[1]
            eye = torch.eye(n, dtype=torch.bool, device=x.device)
            # A padded query may attend to itself only, so no row is fully masked (NaN-free);
            # real queries never see padded keys.
            allowed = valid[:, None, None, :] | eye
            if self.causal:
                allowed = allowed & torch.ones(n, n, dtype=torch.bool, device=x.device).tril()
            attn_mask = allowed
        for block in self.blocks:
            x = block(x, attn_mask, self.causal)
        return self.ln_f(x)


class _Embedder(nn.Module):
    """State, action and timestep embeddings shared in shape by encoder and policy."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: OPPOConfig) -> None:
        super().__init__()
        self.state = nn.Linear(obs_dim, cfg.embed_dim)
        self.action = nn.Linear(act_dim, cfg.embed_dim)
        self.timestep = nn.Embedding(cfg.max_timestep, cfg.embed_dim)
        self.ln = nn.LayerNorm(cfg.embed_dim)
        self.drop = nn.Dropout(cfg.dropout)


def _interleave(*tokens: torch.Tensor) -> torch.Tensor:
    """(B, T, D) tensors -> (B, len(tokens) * T, D), step-major: t0 tokens, t1 tokens, ..."""
    B, T, D = tokens[0].shape
    return torch.stack(tokens, dim=2).reshape(B, len(tokens) * T, D)


class HindsightEncoder(nn.Module):
    """I_theta: bidirectional transformer over (s_1, a_1, s_2, a_2, ...) -> z of size Z."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: OPPOConfig) -> None:
        super().__init__()
        self.embed = _Embedder(obs_dim, act_dim, cfg)
        self.body = Transformer(cfg.embed_dim, cfg.n_layer, cfg.encoder_heads, cfg.ffn_mult,
                                cfg.dropout, cfg.activation, causal=False)
        self.head = nn.Linear(cfg.embed_dim, cfg.z_dim)

    def forward(self, states: torch.Tensor, actions: torch.Tensor, timesteps: torch.Tensor,
                mask: torch.Tensor) -> torch.Tensor:
        """states (B,T,S), actions (B,T,A), timesteps (B,T) long, mask (B,T) bool -> (B,Z)."""
        e = self.embed
        time = e.timestep(timesteps)
        x = _interleave(e.state(states) + time, e.action(actions) + time)
        valid = mask.repeat_interleave(2, dim=1)
        h = self.body(e.drop(e.ln(x)), valid)
        weights = valid.unsqueeze(-1).to(h.dtype)
        pooled = (h * weights).sum(1) / weights.sum(1).clamp_min(1.0)
        return self.head(pooled)


class ContextPolicy(nn.Module):
    """pi(a | s, z): causal transformer over (z, s_t, a_t) per step; a_t read at s_t's token."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: OPPOConfig,
                 action_low: torch.Tensor, action_high: torch.Tensor) -> None:
        super().__init__()
        self.embed = _Embedder(obs_dim, act_dim, cfg)
        self.context = nn.Linear(cfg.z_dim, cfg.embed_dim)
        self.body = Transformer(cfg.embed_dim, cfg.n_layer, cfg.policy_heads, cfg.ffn_mult,
                                cfg.dropout, cfg.activation, causal=True)
        self.head = nn.Linear(cfg.embed_dim, act_dim)
        self.action_scale: torch.Tensor
        self.action_bias: torch.Tensor
        self.register_buffer("action_scale", (action_high - action_low) / 2)
        self.register_buffer("action_bias", (action_high + action_low) / 2)

    def forward(self, states: torch.Tensor, actions: torch.Tensor, z: torch.Tensor,
                timesteps: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """z (B,Z) is placed in every step's context token; returns actions (B,T,A)."""
        e = self.embed
        B, T, _ = states.shape
        time = e.timestep(timesteps)
        ctx = self.context(z).unsqueeze(1).expand(B, T, -1)
        x = _interleave(ctx + time, e.state(states) + time, e.action(actions) + time)
        h = self.body(e.drop(e.ln(x)), mask.repeat_interleave(3, dim=1))
        state_tokens = h.view(B, T, 3, -1)[:, :, 1]
        return torch.tanh(self.head(state_tokens)) * self.action_scale + self.action_bias

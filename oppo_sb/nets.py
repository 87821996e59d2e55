"""Networks: one transformer that serves both the encoder I_theta and the policy pi(a | s, z).

Shapes: B batch, T steps, D embedding width, S obs size, A action size, Z context size.
Masks are boolean with True marking a real (non-padded) step; None means no step is padded
(the caller knows that on the host, so the networks never branch on a tensor's values).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from oppo_sb.config import OPPOConfig


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """Inverted dropout drawing 15 random bits per element (``F.dropout`` draws a float per
    element and costs about a fifth of a CPU training step). Drop rate p, to within 2^-15."""
    if not training or p == 0.0:
        return x
    threshold = round(p * 32768)
    n = x.numel()
    # random_() fills int64 with values in [0, 2^63): the low 15 bits of each of its four
    # 16-bit lanes are uniform.
    bits = torch.empty((n + 3) // 4, dtype=torch.int64, device=x.device).random_()
    lanes = bits.view(torch.int16)[:n].view(x.shape) & 0x7FFF
    keep = lanes >= threshold
    return x * keep.to(x.dtype).mul_(32768 / (32768 - threshold))


class BitDropout(nn.Module):
    """The :func:`dropout` above as a module (torch's ``nn.Dropout`` draws a float per element)."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)


class SelfAttention(nn.Module):
    def __init__(self, dim: int, n_head: int, dropout: float) -> None:
        super().__init__()
        self.n_head = n_head
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout
        self.resid_dropout = BitDropout(dropout)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None, causal: bool,
                query: slice | None = None) -> torch.Tensor:
        """x (B,N,D); attn_mask (B,1,N,N) bool or None; ``query`` keeps those query rows
        (keys and values stay every position's)."""
        B, N, D = x.shape
        q, k, v = self.qkv(x).view(B, N, 3, self.n_head, D // self.n_head).permute(2, 0, 3, 1, 4)
        if query is not None:
            q = q[:, :, query]
            if attn_mask is None and causal:
                keys = torch.arange(N, device=x.device)
                attn_mask = keys[query, None] >= keys  # (rows, N)
            elif attn_mask is not None:
                attn_mask = attn_mask[:, :, query]
            causal = False
        if self.training and self.dropout > 0:
            y = self._attend_with_dropout(q, k, v, attn_mask, causal)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask,
                                               is_causal=causal and attn_mask is None)
        return self.resid_dropout(self.proj(y.transpose(1, 2).reshape(B, -1, D)))

    def _attend_with_dropout(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                             attn_mask: torch.Tensor | None, causal: bool) -> torch.Tensor:
        scores = (q @ k.transpose(-2, -1)) * (q.shape[-1] ** -0.5)
        if attn_mask is None and causal:
            n = scores.shape[-1]
            attn_mask = torch.ones(n, n, dtype=torch.bool, device=q.device).tril()
        if attn_mask is not None:
            scores = scores.masked_fill(~attn_mask, float("-inf"))
        return dropout(scores.softmax(-1), self.dropout, True) @ v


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
            BitDropout(dropout),
        )

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None, causal: bool,
                query: slice | None = None) -> torch.Tensor:
        h = self.attn(self.ln1(x), attn_mask, causal, query)
        x = (x if query is None else x[:, query]) + h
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

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None = None,
                query: slice | None = None) -> torch.Tensor:
        """x: (B, N, D) tokens; valid: (B, N) bool or None when nothing is padded.
        With ``query`` (a slice of positions) the last block computes those positions only,
        (B, rows, D): what a reader of some outputs needs, at a fraction of the work."""
        attn_mask = None
        if valid is not None:
            allowed = attendable(valid)[:, None]
            if self.causal:
                n = x.shape[1]
                allowed = allowed & torch.ones(n, n, dtype=torch.bool, device=x.device).tril()
            attn_mask = allowed
        last = len(self.blocks) - 1
        for depth, block in enumerate(self.blocks):
            x = block(x, attn_mask, self.causal, query if depth == last else None)
        return self.ln_f(x)


def attendable(valid: torch.Tensor) -> torch.Tensor:
    """(B, N) valid steps -> (B, N, N): which keys each query may see. A padded query attends
    to itself only, so no row is fully masked (NaN-free); real queries never see padded keys.
    Causality is applied on top by the caller."""
    n = valid.shape[1]
    return valid[:, None, :] | torch.eye(n, dtype=torch.bool, device=valid.device)


class _Embedder(nn.Module):
    """State, action and timestep embeddings shared in shape by encoder and policy."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: OPPOConfig) -> None:
        super().__init__()
        self.state = nn.Linear(obs_dim, cfg.embed_dim)
        self.action = nn.Linear(act_dim, cfg.embed_dim)
        self.timestep = nn.Embedding(cfg.max_timestep, cfg.embed_dim)
        self.ln = nn.LayerNorm(cfg.embed_dim)
        self.drop = BitDropout(cfg.dropout)


def _interleave(*tokens: torch.Tensor) -> torch.Tensor:
    """(B, T, D) tensors -> (B, len(tokens) * T, D), step-major: t0 tokens, t1 tokens, ..."""
    B, T, D = tokens[0].shape
    return torch.stack(tokens, dim=2).reshape(B, len(tokens) * T, D)


def init_weights(module: nn.Module, scheme: str) -> None:
    """``gpt2``: every Linear and Embedding weight normal(0, 0.02), biases zero, LayerNorms
    at (1, 0); ``torch`` keeps PyTorch's defaults."""
    if scheme != "gpt2":
        return
    for m in module.modules():
        if isinstance(m, nn.Linear | nn.Embedding):
            nn.init.normal_(m.weight, 0.0, 0.02)
        if isinstance(m, nn.Linear) and m.bias is not None:
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class HindsightEncoder(nn.Module):
    """I_theta: bidirectional transformer over (s_1, a_1, s_2, a_2, ...) -> z of size Z."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: OPPOConfig) -> None:
        super().__init__()
        self.embed = _Embedder(obs_dim, act_dim, cfg)
        self.body = Transformer(cfg.embed_dim, cfg.n_layer, cfg.encoder_heads, cfg.ffn_mult,
                                cfg.dropout, cfg.activation, causal=False)
        self.head = nn.Linear(cfg.embed_dim, cfg.z_dim)
        init_weights(self, cfg.init)

    def forward(self, states: torch.Tensor, actions: torch.Tensor, timesteps: torch.Tensor,
                mask: torch.Tensor | None) -> torch.Tensor:
        """states (B,T,S), actions (B,T,A), timesteps (B,T) long, mask (B,T) bool -> (B,Z)."""
        e = self.embed
        time = e.timestep(timesteps)
        x = _interleave(e.state(states) + time, e.action(actions) + time)
        valid = None if mask is None else mask.repeat_interleave(2, dim=1)
        h = self.body(e.drop(e.ln(x)), valid)
        if valid is None:
            pooled = h.mean(1)
        else:
            weights = valid.unsqueeze(-1).to(h.dtype)
            pooled = (h * weights).sum(1) / weights.sum(1).clamp_min(1.0)
        return self.head(pooled).float()


class ContextPolicy(nn.Module):
    """pi(a | s, z): causal transformer over (z, s_t, a_t) per step; a_t read at s_t's token.

    :meth:`forward` serves training and analysis; :meth:`act` is the same function of its
    inputs for acting only (the newest step's action, dropout off, no autograd), written for
    acting's small sizes (see its docstring)."""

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
        init_weights(self, cfg.init)
        # act's plan, rebuilt when these weights change (plain attributes, not in state_dict)
        self._weights = [m.weight for m in self.modules() if isinstance(m, nn.Linear)]
        self._plan: tuple[Any, tuple[Any, ...]] = ((), ())
        self._generation = 0  # counts weights_changed() calls
        self._bias: torch.Tensor | None = None

    def forward(self, states: torch.Tensor, actions: torch.Tensor, z: torch.Tensor,
                timesteps: torch.Tensor, mask: torch.Tensor | None,
                last_only: bool = False) -> torch.Tensor:
        """z (B,Z) is placed in every step's context token; returns actions (B,T,A), or
        (B,1,A) for the newest step only with ``last_only`` (what acting needs)."""
        e = self.embed
        B, T, _ = states.shape
        time = e.timestep(timesteps)
        ctx = self.context(z).unsqueeze(1).expand(B, T, -1)
        x = _interleave(ctx + time, e.state(states) + time, e.action(actions) + time)
        valid = None if mask is None else mask.repeat_interleave(3, dim=1)
        # Only the state tokens' outputs are read: the last block computes those rows alone.
        query = slice(3 * T - 2, 3 * T - 1) if last_only else slice(1, None, 3)
        state_tokens = self.body(e.drop(e.ln(x)), valid, query=query)
        return torch.tanh(self.head(state_tokens).float()) * self.action_scale + self.action_bias

    @torch.inference_mode()
    def act(self, states: torch.Tensor, actions: torch.Tensor, z: torch.Tensor,
            timesteps: torch.Tensor, mask: torch.Tensor | None,
            arithmetic: Callable[..., torch.Tensor] | None = None) -> torch.Tensor:
        """The newest step's action (B, A): ``forward(..., last_only=True)[:, -1]`` in eval
        mode, to float rounding, for acting only. Faster at acting's small sizes: it multiplies
        by contiguous transposed copies of the weights (MKL's small products ran up to 2.8x
        faster on that layout), attends with three plain products on a cached causal bias (a
        little faster than SDPA at these sizes, and no mask built per call), leaves out the
        newest action token (no earlier token sees it) and reads no module attribute per step.

        The copies are rebuilt when a weight's version counter or storage moves and after
        :meth:`weights_changed`, so acting follows training. A fused optimizer's step moves
        neither (OPPO's own optimizer calls :meth:`weights_changed` from a step hook), nor
        does a write through ``.data``: after those, call it yourself. ``arithmetic``
        replaces :func:`acting_forward`, same signature (``OPPO(compile=True)`` passes it
        compiled)."""
        run = acting_forward if arithmetic is None else arithmetic
        return run(self._acting_plan(), self._causal_bias(3 * states.shape[1] - 1, z), states,
                   actions, z, timesteps, mask)

    def weights_changed(self) -> None:
        """Tell :meth:`act` that the weights changed where their version counters do not
        show it: a fused optimizer's step writes in place without bumping them (OPPO's own
        optimizer calls this from a step hook)."""
        self._generation += 1

    def _acting_plan(self) -> tuple[Any, ...]:
        """What :meth:`act` reads: each Linear as (weight transposed and contiguous, bias),
        each LayerNorm as (weight, bias, eps); rebuilt after any weight changes."""
        key = (self._generation, [(w._version, w.data_ptr()) for w in self._weights])
        if key == self._plan[0]:
            return self._plan[1]

        def linear(m: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
            assert isinstance(m, nn.Linear) and m.bias is not None
            return m.weight.detach().t().contiguous(), m.bias.detach()

        def norm(m: nn.Module) -> tuple[Any, ...]:
            assert isinstance(m, nn.LayerNorm)
            return m.weight.detach(), m.bias.detach(), m.eps

        def layer(b: nn.Module) -> tuple[Any, ...]:
            assert isinstance(b, Block)
            return (norm(b.ln1), linear(b.attn.qkv), linear(b.attn.proj), norm(b.ln2),
                    linear(b.mlp[0]), linear(b.mlp[2]), b.attn.n_head,
                    torch.relu_ if isinstance(b.mlp[1], nn.ReLU) else F.gelu)

        blocks = [layer(b) for b in self.body.blocks]
        e = self.embed
        plan = (linear(self.context), linear(e.state), linear(e.action),
                e.timestep.weight.detach(), norm(e.ln), blocks, norm(self.body.ln_f),
                linear(self.head), self.action_scale, self.action_bias)
        self._plan = (key, plan)
        return plan

    def _causal_bias(self, n: int, like: torch.Tensor) -> torch.Tensor:
        """(n, n): 0 where a query may attend, -inf above the diagonal (cached)."""
        bias = self._bias
        if bias is None or bias.shape[0] != n or bias.dtype != like.dtype \
                or bias.device != like.device:
            bias = self._bias = torch.full((n, n), float("-inf"), dtype=like.dtype,
                                           device=like.device).triu_(1)
        return bias


def acting_forward(plan: tuple[Any, ...], bias: torch.Tensor, states: torch.Tensor,
                   actions: torch.Tensor, z: torch.Tensor, timesteps: torch.Tensor,
                   mask: torch.Tensor | None) -> torch.Tensor:
    """:meth:`ContextPolicy.act`'s arithmetic on its plan and its (n, n) causal ``bias`` (a
    free function of tensors, so ``torch.compile`` takes the weights as inputs and follows
    training)."""
    context, state, action, time_table, ln, blocks, ln_f, head, scale, shift = plan
    B, T, _ = states.shape
    D = time_table.shape[1]
    n = 3 * T - 1  # tokens up to the newest state token, the query
    tokens = torch.stack((_matmul(context, z).unsqueeze(1).expand(B, T, D),
                          _matmul(state, states), _matmul(action, actions)), 2)
    tokens = tokens + torch.embedding(time_table, timesteps).unsqueeze(2)  # fp32 in autocast
    x = torch.layer_norm(tokens.view(B, 3 * T, D)[:, :n], (D,), *ln).view(B * n, D)
    if mask is not None:  # the keys Transformer.forward allows, one (n, n) per head
        heads = blocks[0][6]
        allowed = attendable(mask.repeat_interleave(3, dim=1)[:, :n])
        bias = bias.masked_fill(~allowed, float("-inf")).repeat_interleave(heads, dim=0)
    for depth, (ln1, qkv, proj, ln2, fc1, fc2, heads, activation) in enumerate(blocks):
        dh = D // heads
        parts = torch.addmm(qkv[1], torch.layer_norm(x, (D,), *ln1), qkv[0])
        if heads == 1:
            q, k, v = parts.view(B, n, 3, D).unbind(2)
        else:
            q, k, v = parts.view(B, n, 3, heads, dh).permute(2, 0, 3, 1, 4).reshape(
                3, B * heads, n, dh).unbind(0)
        rows = n
        if depth == len(blocks) - 1:  # the last block computes the query's row only
            rows, q, bias = 1, q[:, -1:], bias[..., -1:, :]
            x = x.view(B, n, D)[:, -1]
        y = _attend(q, k, v, bias, dh ** -0.5)
        if heads > 1:
            y = y.view(B, heads, rows, dh).transpose(1, 2)
        # Residuals out of place, as the module adds them: under autocast the stream stays fp32.
        x = x + torch.addmm(proj[1], y.reshape(B * rows, D), proj[0])
        hidden = activation(torch.addmm(fc1[1], torch.layer_norm(x, (D,), *ln2), fc1[0]))
        x = x + torch.addmm(fc2[1], hidden, fc2[0])
    x = torch.layer_norm(x, (D,), *ln_f)
    return torch.tanh(torch.addmm(head[1], x, head[0]).float()) * scale + shift


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor,
            scale: float) -> torch.Tensor:
    """softmax(q k^T scale + bias) v for q (G, rows, d), k and v (G, n, d), bias broadcast to
    (G, rows, n); one group (batch 1, one head) runs as cheaper 2-D products."""
    if q.shape[0] == 1:
        scores = torch.addmm(bias.reshape(-1, bias.shape[-1]), q[0], k[0].t(), alpha=scale)
        return torch.mm(scores.softmax(-1), v[0]).unsqueeze(0)
    return torch.bmm(torch.baddbmm(bias, q, k.transpose(1, 2), alpha=scale).softmax(-1), v)


def _matmul(linear: tuple[torch.Tensor, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """A Linear, as (transposed weight, bias), on x (..., in)."""
    out = torch.addmm(linear[1], x.reshape(-1, x.shape[-1]), linear[0])
    return out.view(*x.shape[:-1], out.shape[-1])

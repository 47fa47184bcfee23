"""Attention blocks and heads shared by every navigator variant.

Attention is written with explicit ``nn.Linear`` projections and ``torch.matmul`` so that both thop
(which counts the projections) and FlopCounterMode (which also counts the products) see it.
Masks travel as additive biases: 0 for a visible key, ``MASK_VALUE`` for a hidden one.
"""

from __future__ import annotations

import math

import torch
from torch import nn

MASK_VALUE = -1e4  # finite: softmax gives exactly 0 in float32, and KL/CE never see inf - inf


def key_bias(mask: torch.Tensor) -> torch.Tensor:
    """Additive attention bias ``[B, 1, 1, Lk]`` from a key mask ``[B, Lk]`` (True = visible)."""
    return (~mask).to(torch.float32)[:, None, None, :] * MASK_VALUE


class Dropout(nn.Module):
    """Dropout whose mask comes from random bytes: drop where a uniform byte is below round(256 p).

    The drop rate is ``p`` rounded to a multiple of 1/256 (0.1 -> 0.1016) and kept elements are scaled by
    the inverse of the true keep rate. Eight mask bytes per generated 64-bit word make it ~2.5x cheaper on
    CPU than ``nn.Dropout``'s per-element Bernoulli draws, which took 8% of a teacher-small training
    iteration (docs/results.md). Uses (and advances) torch's default generator.
    """

    def __init__(self, p: float):
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout rate must lie in [0, 1), got {p}")
        self.p = p
        self.threshold = round(256 * p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.threshold == 0:
            return x
        n = x.numel()
        words = torch.empty((n + 7) // 8, dtype=torch.int64, device=x.device).random_(-(2**63), None)
        keep = words.view(torch.uint8)[:n].view(x.shape) >= self.threshold
        return x * keep.to(x.dtype) * (256.0 / (256 - self.threshold))

    def extra_repr(self) -> str:
        return f"p={self.p}"


class MultiHeadAttention(nn.Module):
    """Multi-head attention of ``x [B, Lq, d]`` over ``ctx [B, Lk, d]`` with an additive bias."""

    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(d, d)
        self.k = nn.Linear(d, d)
        self.v = nn.Linear(d, d)
        self.out = nn.Linear(d, d)
        self.dropout = Dropout(dropout)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)

    def forward(self, x, ctx, bias=None):
        """Returns ``[B, Lq, d]`` and the attention probabilities ``[B, H, Lq, Lk]``."""
        q, k, v = self._split(self.q(x)), self._split(self.k(ctx)), self._split(self.v(ctx))
        scores = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(q.shape[-1])
        if bias is not None:
            scores = scores + bias
        probs = scores.softmax(dim=-1)
        mixed = torch.matmul(self.dropout(probs), v).transpose(1, 2)  # [B, Lq, H, d/H]
        # the merged shape read from the tensor itself, so an ONNX export folds it into one Reshape
        mixed = mixed.reshape(mixed.shape[0], mixed.shape[1], -1)
        return self.out(mixed), probs


class FeedForward(nn.Module):
    def __init__(self, d: int, mult: int, dropout: float):
        super().__init__()
        self.up = nn.Linear(d, mult * d)
        self.act = nn.GELU()
        self.down = nn.Linear(mult * d, d)
        self.dropout = Dropout(dropout)

    def forward(self, x):
        return self.dropout(self.down(self.act(self.up(x))))


class Block(nn.Module):
    """Pre-norm residual block: [cross-attention to ctx] -> [self-attention] -> [FFN].

    ``forward(x [B,Lq,d], ctx_bias, ctx [B,Lk,d], self_bias) -> (x, probs)`` where ``probs`` is the
    cross-attention map (or the self-attention map of a block without cross-attention).
    ``attn_residual=False``: the attention's output replaces ``x`` instead of being added to it
    (``x = Attn(LN(x))``, the paper's eq. 1 and eq. 3); the FFN keeps its residual.
    """

    def __init__(
        self,
        d: int,
        heads: int,
        dropout: float,
        cross: bool = False,
        self_attn: bool = False,
        ffn: bool = True,
        ffn_mult: int = 4,
        attn_residual: bool = True,
    ):
        super().__init__()
        self.attn_residual = attn_residual
        self.cross = MultiHeadAttention(d, heads, dropout) if cross else None
        self.cross_norm = nn.LayerNorm(d) if cross else None
        self.attn = MultiHeadAttention(d, heads, dropout) if self_attn else None
        self.attn_norm = nn.LayerNorm(d) if self_attn else None
        self.ffn = FeedForward(d, ffn_mult, dropout) if ffn else None
        self.ffn_norm = nn.LayerNorm(d) if ffn else None
        self.dropout = Dropout(dropout)

    def forward(self, x, ctx_bias=None, ctx=None, self_bias=None):
        probs = None
        if self.cross is not None:
            assert self.cross_norm is not None  # built together
            update, probs = self.cross(self.cross_norm(x), ctx, ctx_bias)
            x = x + self.dropout(update) if self.attn_residual else self.dropout(update)
        if self.attn is not None:
            assert self.attn_norm is not None  # built together
            h = self.attn_norm(x)
            update, self_probs = self.attn(h, h, self_bias)
            x = x + self.dropout(update) if self.attn_residual else self.dropout(update)
            probs = self_probs if probs is None else probs
        if self.ffn is not None:
            assert self.ffn_norm is not None  # built together
            x = x + self.ffn(self.ffn_norm(x))
        return x, probs


class ClsHead(nn.Module):
    """DUET's ClsPrediction: Linear -> ReLU -> LayerNorm -> Linear(1); ``[..., d_in] -> [...]``."""

    def __init__(self, d: int, d_in: int | None = None):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in or d, d), nn.ReLU(), nn.LayerNorm(d), nn.Linear(d, 1))

    def forward(self, x):
        return self.net(x).squeeze(-1)

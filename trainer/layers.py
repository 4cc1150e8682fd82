"""Transformer building blocks shared by the geometric module, the point head and the small policy.

`Attention` takes an optional positional transform: an object with `on_q`, `on_k`, `on_v` and
`on_o`, each mapping (B, heads, S, head_dim) to the same shape. 2D RoPE rotates queries and keys;
PRoPE also transforms values and outputs (prope.py).
"""

from __future__ import annotations

from typing import Protocol

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class PositionalTransform(Protocol):
    def on_q(self, q: Tensor) -> Tensor: ...
    def on_k(self, k: Tensor) -> Tensor: ...
    def on_v(self, v: Tensor) -> Tensor: ...
    def on_o(self, o: Tensor) -> Tensor: ...


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, ratio: float = 4.0):
        super().__init__()
        hidden = int(dim * ratio)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class Attention(nn.Module):
    """Multi-head attention; self-attention when `context` is None, else cross-attention to it."""

    def __init__(self, dim: int, heads: int, qk_norm: bool = False, context_dim: int | None = None):
        super().__init__()
        if dim % heads:
            raise ValueError(f"width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.head_dim = dim // heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(context_dim or dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()

    def forward(
        self, x: Tensor, mask: Tensor | None = None, pos: PositionalTransform | None = None, context: Tensor | None = None
    ) -> Tensor:
        """x (B, S, dim); mask broadcastable to (B, heads, S, S_ctx), True = may attend."""
        b, s, _ = x.shape
        ctx = x if context is None else context
        q = self.q(x).view(b, s, self.heads, self.head_dim).transpose(1, 2)
        k, v = self.kv(ctx).view(b, ctx.shape[1], 2, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k = self.q_norm(q), self.k_norm(k)
        if pos is not None:
            q, k, v = pos.on_q(q), pos.on_k(k), pos.on_v(v)
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        if pos is not None:
            o = pos.on_o(o)
        return self.proj(o.transpose(1, 2).reshape(b, s, -1))


class Block(nn.Module):
    """Pre-norm transformer block: x + ls(attn(norm(x))), then x + ls(mlp(norm(x))).
    `mlp_ratio` 0 makes it an attention layer alone."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0, qk_norm: bool = False, layerscale: float | None = None):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, qk_norm=qk_norm)
        self.ls1 = LayerScale(dim, layerscale) if layerscale is not None else nn.Identity()
        self.mlp = None
        if mlp_ratio > 0:
            self.norm2 = nn.LayerNorm(dim)
            self.mlp = Mlp(dim, mlp_ratio)
            self.ls2 = LayerScale(dim, layerscale) if layerscale is not None else nn.Identity()

    def forward(self, x: Tensor, mask: Tensor | None = None, pos: PositionalTransform | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), mask=mask, pos=pos))
        if self.mlp is None:
            return x
        return x + self.ls2(self.mlp(self.norm2(x)))


class CrossBlock(nn.Module):
    """Self-attention over x, cross-attention from x to a context, MLP (the small action expert)."""

    def __init__(self, dim: int, heads: int, context_dim: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.self_attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.norm_ctx = nn.LayerNorm(context_dim)
        self.cross_attn = Attention(dim, heads, context_dim=context_dim)
        self.norm3 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, mlp_ratio)

    def forward(self, x: Tensor, context: Tensor, self_mask: Tensor | None = None, context_mask: Tensor | None = None) -> Tensor:
        x = x + self.self_attn(self.norm1(x), mask=self_mask)
        x = x + self.cross_attn(self.norm2(x), mask=context_mask, context=self.norm_ctx(context))
        return x + self.mlp(self.norm3(x))

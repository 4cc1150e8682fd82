"""The pre-norm transformer block shared by the encoder, the decoder and the task decoders.

Parameter names follow yyfz/Pi3 @ 9fa3ddb: pi3/models/dinov2/layers/block.py (`Block`, used by the
DINOv2 encoder), pi3/models/layers/block.py (`BlockRope`, decoder and task decoders),
pi3/models/layers/attention.py (`FlashAttention`, `FlashAttentionRope`),
pi3/models/dinov2/layers/mlp.py and layer_scale.py. The three upstream variants differ only in
QK norm, LayerScale and RoPE, which are switches here.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .rope import RotaryPositions

# Block norms use eps 1e-6; the per-head QK norms keep nn.LayerNorm's default 1e-5 because upstream's
# BlockRope does not pass its norm layer on to the attention.
BLOCK_NORM_EPS = 1e-6


class SelfAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int, qk_norm: bool) -> None:
        super().__init__()
        self.num_heads = num_heads
        head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm: nn.Module = nn.LayerNorm(head_dim) if qk_norm else nn.Identity()
        self.k_norm: nn.Module = nn.LayerNorm(head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, rope: RotaryPositions | None) -> Tensor:
        batch, length, dim = x.shape
        qkv = self.qkv(x).unflatten(-1, (3, self.num_heads, dim // self.num_heads))
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, heads, L, head_dim)
        # LayerNorm runs in fp32 under autocast; cast back so q, k, v share one dtype as upstream.
        q, k = self.q_norm(q).to(v.dtype), self.k_norm(k).to(v.dtype)
        if rope is not None:
            q, k = rope.apply(q), rope.apply(k)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(batch, length, dim))


class FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class TransformerBlock(nn.Module):
    """x + ls1(attn(norm1(x))), then x + ls2(mlp(norm2(x))).

    layer_scale=None builds no LayerScale (the task decoders have none); RoPE is applied when the
    caller passes rotary positions (the encoder passes none).
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: int, *, qk_norm: bool, layer_scale: float | None) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=BLOCK_NORM_EPS)
        self.attn = SelfAttention(dim, num_heads, qk_norm)
        self.ls1: nn.Module = LayerScale(dim, layer_scale) if layer_scale is not None else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=BLOCK_NORM_EPS)
        self.mlp = FeedForward(dim, dim * mlp_ratio)
        self.ls2: nn.Module = LayerScale(dim, layer_scale) if layer_scale is not None else nn.Identity()

    def forward(self, x: Tensor, rope: RotaryPositions | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope))
        return x + self.ls2(self.mlp(self.norm2(x)))

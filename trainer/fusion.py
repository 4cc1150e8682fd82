"""The geometric module: ray embedding, frame attention, cross-view attention with PRoPE.

    tokens (B, V, N, D) from the vision encoder
      + ray embedding of each view's K                 (zero-initialised; --no-ray removes it)
      -> frame attention: one block per view, 2D RoPE  (views independent)
      -> global attention: one block over all valid tokens of all views, PRoPE from K and c2w
         (--no-prope keeps the block and its patch RoPE, without the camera matrices)
    fused tokens (B, V, N, D); invalid views are masked out as keys and their outputs zeroed.

Each of the two is a pre-norm residual attention layer; `mlp_ratio` > 0 adds an MLP and makes it a
full transformer block. The paper specifies neither the fusion blocks' MLP nor their QK norm; this
project's choice, the default here and in both recipes, is attention layers alone (mlp_ratio 0,
no QK norm): the paper describes the fusion as attention, and the MLPs would add a third to the
module's cost for the small policy (benchmarks/bench_train_step.py). Residual branches carry
LayerScale (0.01), so a pretrained encoder's tokens pass nearly unchanged at step 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from cache_schemas.format import RESOLUTION
from cache_schemas.validation import NonNegativeFloat, Positive, schema
from trainer.layers import Block
from trainer.prope import PRoPE, placeholder_cameras
from trainer.ray_embedding import RayEmbedding
from trainer.rope import Rope2D


@schema
@dataclass(frozen=True)
class GeometryConfig:
    enabled: bool = True  # False: no geometric module at all (tokens pass through; benchmarks)
    ray_embedding: bool = True
    prope: bool = True
    heads: Positive = 8
    mlp_ratio: NonNegativeFloat = 0.0  # attention-only fusion layers: the project's choice (module docstring)
    layerscale: float = 0.01
    qk_norm: bool = False


class GeometricModule(nn.Module):
    def __init__(self, dim: int, config: GeometryConfig, grid: int = 16, image_size: int = RESOLUTION):
        super().__init__()
        self.config, self.grid, self.image_size = config, grid, image_size
        self.ray_embedding = RayEmbedding(dim, grid, image_size) if config.enabled and config.ray_embedding else None
        kw = {"mlp_ratio": config.mlp_ratio, "qk_norm": config.qk_norm, "layerscale": config.layerscale}
        self.frame_block = Block(dim, config.heads, **kw) if config.enabled else None
        self.global_block = Block(dim, config.heads, **kw) if config.enabled else None
        self.head_dim = dim // config.heads
        self.frame_rope = Rope2D(self.head_dim, grid)

    def forward(self, tokens: Tensor, K: Tensor, c2w: Tensor, valid: Tensor) -> Tensor:
        b, v, n, d = tokens.shape
        padded = not bool(valid.all())
        keep = valid[:, :, None, None]
        K, c2w = placeholder_cameras(K.float(), c2w.float(), valid, self.image_size, self.image_size)
        x = torch.where(keep, tokens, torch.zeros((), dtype=tokens.dtype, device=tokens.device)) if padded else tokens
        if not self.config.enabled:
            return x
        if self.ray_embedding is not None:
            x = self.ray_embedding(x, K)
        x = self.frame_block(x.reshape(b * v, n, d), pos=self.frame_rope).reshape(b, v * n, d)
        prope = PRoPE(K, c2w, valid, grid=self.grid, head_dim=self.head_dim, image_size=self.image_size, use_cameras=self.config.prope)
        x = self.global_block(x, mask=cross_view_mask(valid, n) if padded else None, pos=prope)
        x = x.reshape(b, v, n, d)
        return torch.where(keep, x, torch.zeros((), dtype=x.dtype, device=x.device)) if padded else x


def cross_view_mask(valid: Tensor, tokens_per_view: int) -> Tensor | None:
    """(B, 1, V*N, V*N) True where query i may attend key j: j's view is valid, or i and j share a
    view (so a padded view's queries still have keys and stay finite)."""
    v = valid.shape[1]
    key_ok = valid.repeat_interleave(tokens_per_view, dim=1)  # (B, S)
    view_of = torch.arange(v, device=valid.device).repeat_interleave(tokens_per_view)
    same_view = view_of[:, None] == view_of[None, :]
    return (key_ok[:, None, :] | same_view[None]).unsqueeze(1)

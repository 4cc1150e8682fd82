"""The training-only point head (docs/design.md, "Trainer"), attached to the fused tokens.

Per view: linear to width 512; 2 transformer blocks (8 heads, 2D rotary positions, QK norm, MLP
ratio 4, LayerScale 0.01); the 16 x 16 token grid as a feature map through 3 transposed-convolution
stages (256, 128, 64 channels, each doubling the resolution, then a 3x3 convolution); two
zero-initialised 1x1 outputs, ray (2) and log z (1); bilinear to 224 x 224. The 1x1 outputs are
applied before the bilinear resize: both are linear, so this equals resizing the 64 channels first
and costs 21x fewer operations. It is not part of exported inference weights (train.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cache_schemas.format import RESOLUTION
from cache_schemas.validation import NonNegative, NonNegativeFloat, Positive, schema
from trainer.layers import Block
from trainer.rope import Rope2D


@schema
@dataclass(frozen=True)
class PointHeadConfig:
    width: Positive = 512
    depth: Positive = 2
    heads: Positive = 8
    mlp_ratio: NonNegativeFloat = 4.0
    layerscale: float = 0.01
    channels: tuple[Positive, ...] = (256, 128, 64)
    # Output side in pixels; 0: the image size. A smaller one (a divisor) is supervised by the
    # targets pooled to it (losses.pooled_targets): far cheaper on a CPU.
    output_size: NonNegative = 0


class PointHead(nn.Module):
    def __init__(self, in_dim: int, config: PointHeadConfig, grid: int = 16, image_size: int = RESOLUTION):
        super().__init__()
        self.grid, self.image_size = grid, image_size
        self.output_size = config.output_size or image_size
        if image_size % self.output_size:
            raise ValueError(f"point head output size {self.output_size} does not divide the image size {image_size}")
        w = config.width
        self.proj = nn.Linear(in_dim, w)
        self.rope = Rope2D(w // config.heads, grid)
        self.blocks = nn.ModuleList(
            Block(w, config.heads, mlp_ratio=config.mlp_ratio, qk_norm=True, layerscale=config.layerscale) for _ in range(config.depth)
        )
        self.norm = nn.LayerNorm(w)
        stages = []
        c_in = w
        for c in config.channels:
            stages += [nn.ConvTranspose2d(c_in, c, kernel_size=2, stride=2), nn.GELU(), nn.Conv2d(c, c, 3, padding=1), nn.GELU()]
            c_in = c
        self.upsample = nn.Sequential(*stages)
        self.ray_out = nn.Conv2d(c_in, 2, 1)
        self.log_z_out = nn.Conv2d(c_in, 1, 1)
        for layer in (self.ray_out, self.log_z_out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, tokens: Tensor) -> Tensor:
        """tokens (B, V, N, D) -> (B, V, 3, S, S): ray_x, ray_y, log_z at the output size S."""
        b, v, n, _ = tokens.shape
        x = self.proj(tokens.reshape(b * v, n, -1))
        for block in self.blocks:
            x = block(x, pos=self.rope)
        x = self.norm(x).transpose(1, 2).reshape(b * v, -1, self.grid, self.grid)
        x = self.upsample(x)
        out = F.interpolate(
            torch.cat([self.ray_out(x), self.log_z_out(x)], dim=1),
            size=(self.output_size, self.output_size),
            mode="bilinear",
            align_corners=False,
        )
        return out.reshape(b, v, 3, self.output_size, self.output_size)

"""MoGe-style convolutional head: patch features -> full-resolution maps.

Follows yyfz/Pi3 @ 9fa3ddb, pi3/models/layers/conv_head.py (`ConvHead` as configured in
pi3/models/pi3x.py: projects = identity, dim_times_res_block_hidden=2, num_res_blocks=2,
group_norm, last_res_blocks=0, last_conv_size=1, using_uv=True) and
`normalized_view_plane_uv`. Each transposed-conv stage doubles the grid; a 2-channel UV grid is
appended before every stage and before the output convs so the head knows the aspect ratio.

The nn.Sequential nesting is deliberate: it reproduces the checkpoint's key layout
(`upsample_blocks.<stage>.0.0` transposed conv, `.0.1` conv, `.<1..>` residual blocks with
`layers.<i>`; `output_block.<j>.0` and `.2` convs).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import Pi3XConfig


def view_plane_uv(height: int, width: int, aspect_ratio: float, like: Tensor) -> Tensor:
    """(B, 2, height, width) cell-centre coordinates; the image diagonal spans [-1, 1].

    Channel 0 (u) runs along the width, channel 1 (v) along the height; B and dtype follow `like`.
    """
    span_x = aspect_ratio / (1 + aspect_ratio**2) ** 0.5
    span_y = 1 / (1 + aspect_ratio**2) ** 0.5
    u_end = span_x * (width - 1) / width
    v_end = span_y * (height - 1) / height
    u = torch.linspace(-u_end, u_end, width, dtype=like.dtype, device=like.device)
    v = torch.linspace(-v_end, v_end, height, dtype=like.dtype, device=like.device)
    grid = torch.stack([u.expand(height, width), v[:, None].expand(height, width)], dim=0)
    return grid.expand(like.shape[0], -1, -1, -1)


def _conv3x3(c_in: int, c_out: int) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, kernel_size=3, padding=1, padding_mode="replicate")


class ResidualConvBlock(nn.Module):
    def __init__(self, channels: int, hidden: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.GroupNorm(1, channels),
            nn.ReLU(),
            _conv3x3(channels, hidden),
            nn.GroupNorm(hidden // 32, hidden),
            nn.ReLU(),
            _conv3x3(hidden, channels),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.layers(x)


class ConvHead(nn.Module):
    def __init__(self, config: Pi3XConfig, out_channels: tuple[int, ...]) -> None:
        super().__init__()
        self.patch_size = config.patch_size
        widths_in = (config.task_out_dim, *config.head_channels[:-1])
        self.upsample_blocks = nn.ModuleList(
            nn.Sequential(
                nn.Sequential(
                    nn.ConvTranspose2d(c_in + 2, c_out, kernel_size=2, stride=2),
                    _conv3x3(c_out, c_out),
                ),
                *(ResidualConvBlock(c_out, config.head_res_hidden_mult * c_out) for _ in range(config.head_res_blocks)),
            )
            for c_in, c_out in zip(widths_in, config.head_channels)
        )
        last_in = config.head_channels[-1] + 2
        self.output_block = nn.ModuleList(
            nn.Sequential(
                _conv3x3(last_in, config.head_last_channels),
                nn.ReLU(),
                nn.Conv2d(config.head_last_channels, c, kernel_size=1),
            )
            for c in out_channels
        )

    def forward(self, tokens: Tensor, grid_h: int, grid_w: int) -> list[Tensor]:
        """tokens (B, grid_h * grid_w, C) row-major -> one (B, c, H, W) map per output."""
        height, width = grid_h * self.patch_size, grid_w * self.patch_size
        aspect = width / height
        x = tokens.transpose(1, 2).unflatten(2, (grid_h, grid_w))
        for stage in self.upsample_blocks:
            x = stage(torch.cat([x, view_plane_uv(x.shape[-2], x.shape[-1], aspect, x)], dim=1))
        x = F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False)
        x = torch.cat([x, view_plane_uv(height, width, aspect, x)], dim=1)
        return [block(x) for block in self.output_block]

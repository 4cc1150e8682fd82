"""DINOv2 ViT encoder with register tokens (ViT-L/14 + 4 registers at full size).

Follows yyfz/Pi3 @ 9fa3ddb: pi3/models/dinov2/models/vision_transformer.py (`DinoVisionTransformer`:
`prepare_tokens_with_masks`, `interpolate_pos_encoding`, `forward_features`), built as
`dinov2_vitl14_reg(pretrained=False)` in pi3/models/dinov2/hub/backbones.py, i.e. layer-scale init
1.0, bicubic position resize with antialias and no offset. pi3X deletes `mask_token` (masking is a
pre-training feature), so it is absent here too; `head` is an identity and has no weights.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .block import BLOCK_NORM_EPS, TransformerBlock
from .config import Pi3XConfig


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, images: Tensor) -> Tensor:
        return self.proj(images).flatten(2).transpose(1, 2)  # (B, h*w, dim), row-major


class DinoV2Encoder(nn.Module):
    def __init__(self, config: Pi3XConfig) -> None:
        super().__init__()
        dim = config.encoder_dim
        self.patch_size = config.patch_size
        self.pos_grid = config.encoder_pos_grid
        self.patch_embed = PatchEmbed(config.patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.pos_grid**2, dim))
        nn.init.trunc_normal_(self.pos_embed, std=0.02)  # upstream's init; a random-weight net then still sees positions
        self.register_tokens = nn.Parameter(torch.zeros(1, config.encoder_registers, dim))
        self.blocks = nn.ModuleList(
            TransformerBlock(
                dim,
                config.encoder_heads,
                config.mlp_ratio,
                qk_norm=False,
                layer_scale=config.encoder_layer_scale_init,
            )
            for _ in range(config.encoder_depth)
        )
        self.norm = nn.LayerNorm(dim, eps=BLOCK_NORM_EPS)

    def position_embedding(self, grid_h: int, grid_w: int) -> Tensor:
        """(1, 1 + grid_h * grid_w, dim): the class position, then the patch grid resized to (h, w)."""
        if (grid_h, grid_w) == (self.pos_grid, self.pos_grid):
            return self.pos_embed
        table = self.pos_embed.float()
        cls_pos, patch_pos = table[:, :1], table[:, 1:]
        grid = patch_pos.reshape(1, self.pos_grid, self.pos_grid, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(grid_h, grid_w), mode="bicubic", antialias=True)
        return torch.cat([cls_pos, grid.flatten(2).transpose(1, 2)], dim=1)

    def forward(self, images: Tensor) -> Tensor:
        """Normalised images (B, 3, H, W) -> final-norm patch tokens (B, h*w, dim)."""
        grid_h, grid_w = images.shape[-2] // self.patch_size, images.shape[-1] // self.patch_size
        x = self.patch_embed(images)
        # Order matters for the numbers: the class token gets a position, the registers do not.
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1)
        x = x + self.position_embedding(grid_h, grid_w).to(x.dtype)
        registers = self.register_tokens.expand(x.shape[0], -1, -1)
        x = torch.cat([x[:, :1], registers, x[:, 1:]], dim=1)
        for block in self.blocks:
            x = block(x)
        skip = 1 + self.register_tokens.shape[1]
        return self.norm(x)[:, skip:]

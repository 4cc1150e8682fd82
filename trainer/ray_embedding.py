"""Intrinsic-conditioned ray embedding (DESIGN.md, "Trainer").

The ray map of a stored image is q(i, j) = ((j + 0.5 - cx) / fx, (i + 0.5 - cy) / fy) (camera
contract rule 4). A zero-initialised strided convolution projects it onto the patch grid, one
vector per patch token, and the result is added to the vision encoder's output tokens: at step 0 the
tokens are unchanged, so a pretrained encoder's features are untouched until training moves it.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def ray_map(K: Tensor, height: int, width: int) -> Tensor:
    """(..., 3, 3) intrinsics -> (..., 2, height, width) ray coordinates at pixel centres."""
    j = torch.arange(width, dtype=K.dtype, device=K.device) + 0.5
    i = torch.arange(height, dtype=K.dtype, device=K.device) + 0.5
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]
    x = (j[None, :] - cx) / fx
    y = (i[:, None] - cy) / fy
    shape = (*K.shape[:-2], height, width)
    return torch.stack([x.expand(shape), y.expand(shape)], dim=-3)


class RayEmbedding(nn.Module):
    def __init__(self, dim: int, grid: int = 16, image_size: int = 224):
        super().__init__()
        if image_size % grid:
            raise ValueError(f"image size {image_size} is not a multiple of the patch grid {grid}")
        self.grid, self.image_size = grid, image_size
        patch = image_size // grid
        self.proj = nn.Conv2d(2, dim, kernel_size=patch, stride=patch)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, tokens: Tensor, K: Tensor) -> Tensor:
        """tokens (B, V, N, D), K (B, V, 3, 3) of the stored image -> tokens + ray embedding."""
        b, v, n, d = tokens.shape
        rays = ray_map(K.float().reshape(b * v, 3, 3), self.image_size, self.image_size)
        emb = self.proj(rays.to(self.proj.weight.dtype)).flatten(2).transpose(1, 2)  # (B*V, N, D)
        return tokens + emb.reshape(b, v, n, d).to(tokens.dtype)

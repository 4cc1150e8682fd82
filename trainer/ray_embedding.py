"""Intrinsic-conditioned ray embedding (docs/design.md, "Trainer").

The ray map of a stored image is q(i, j) = ((j + 0.5 - cx) / fx, (i + 0.5 - cy) / fy) (camera
contract rule 4). A zero-initialised strided convolution projects it onto the patch grid, one
vector per patch token, and the result is added to the vision encoder's output tokens: at step 0 the
tokens are unchanged, so a pretrained encoder's features are untouched until training moves it.

The ray map is affine in the pixel coordinates, so its projection onto a patch is affine in four
numbers per patch: 1/fx, (j0 + 0.5 - cx)/fx, 1/fy, (i0 + 0.5 - cy)/fy, with (i0, j0) the patch's
top-left pixel. `forward` uses that closed form with the convolution's own weights (exactly the
convolution of the ray map, without building 224 x 224 maps); `convolve` is the direct form, on
the contract's own ray map (cache_schemas.camera.ray_map).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from cache_schemas.camera import ray_map
from cache_schemas.format import RESOLUTION


class RayEmbedding(nn.Module):
    def __init__(self, dim: int, grid: int = 16, image_size: int = RESOLUTION):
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
        w = self.proj.weight  # (D, 2, p, p): channel 0 is ray_x, channel 1 ray_y
        p = w.shape[-1]
        offsets = torch.arange(p, dtype=w.dtype, device=w.device)
        basis = torch.stack(
            [
                (w[:, 0] * offsets[None, None, :]).sum((1, 2)),  # sum of ray_x weights times the column within the patch
                w[:, 0].sum((1, 2)),
                (w[:, 1] * offsets[None, :, None]).sum((1, 2)),  # ray_y weights times the row within the patch
                w[:, 1].sum((1, 2)),
            ]
        )  # (4, D)
        K = K.to(w.dtype)
        fx, fy, cx, cy = (K[..., 0, 0, None], K[..., 1, 1, None], K[..., 0, 2, None], K[..., 1, 2, None])  # (B, V, 1)
        corner = torch.arange(self.grid, dtype=w.dtype, device=w.device) * p + 0.5
        i0, j0 = corner.repeat_interleave(self.grid), corner.repeat(self.grid)  # row-major patches
        features = torch.stack(
            [(1 / fx).expand(*fx.shape[:-1], len(j0)), (j0 - cx) / fx, (1 / fy).expand(*fy.shape[:-1], len(i0)), (i0 - cy) / fy], dim=-1
        )
        emb = features @ basis + self.proj.bias  # (B, V, N, D)
        return tokens + emb.to(tokens.dtype)

    def convolve(self, K: Tensor) -> Tensor:
        """The embedding as the convolution of the explicit ray map: (B, V, N, D)."""
        b, v = K.shape[:2]
        maps = [ray_map(k, self.image_size, self.image_size) for k in K.detach().cpu().double().reshape(b * v, 3, 3).numpy()]
        rays = torch.from_numpy(np.stack(maps)).to(self.proj.weight.device, self.proj.weight.dtype)
        emb = self.proj(rays).flatten(2).transpose(1, 2)
        return emb.reshape(b, v, *emb.shape[1:])

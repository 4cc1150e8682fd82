"""2D rotary position embedding of the pi3 decoders and where each token sits.

Follows yyfz/Pi3 @ 9fa3ddb, pi3/models/layers/pos_embed.py (`RoPE2D`, the pure-PyTorch branch that
upstream always takes, and `PositionGetter`) and the position layout of `Pi3X.decode` in
pi3/models/pi3x.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


def token_positions(grid_h: int, grid_w: int, num_special: int, device: torch.device) -> Tensor:
    """(num_special + grid_h * grid_w, 2) integer (y, x) positions, row-major over the patch grid.

    Patches sit at (row + 1, column + 1); the special (register) tokens that precede them sit at
    (0, 0), so RoPE gives them no position of their own.
    """
    ys, xs = torch.meshgrid(torch.arange(grid_h, device=device), torch.arange(grid_w, device=device), indexing="ij")
    patches = torch.stack([ys.reshape(-1), xs.reshape(-1)], dim=-1) + 1
    special = torch.zeros(num_special, 2, dtype=patches.dtype, device=device)
    return torch.cat([special, patches], dim=0)


def _rotate_half(x: Tensor) -> Tensor:
    first, second = x.chunk(2, dim=-1)
    return torch.cat([-second, first], dim=-1)


def apply_rope_2d(x: Tensor, positions: Tensor, base: float) -> Tensor:
    """Rotate x (B, heads, L, D): the first D/2 channels by the y position, the rest by x.

    positions: (L, 2) integer (y, x), the same for every sample (every frame has the same grid).
    Within each half, channel pairs (i, i + D/4) turn by angle pos * base^(-2i / (D/2)).
    """
    half = x.shape[-1] // 2
    inv_freq = 1.0 / (base ** (torch.arange(0, half, 2, device=x.device, dtype=torch.float32) / half))
    angles = positions.to(torch.float32)[..., None] * inv_freq  # (L, 2, half / 2)
    # Upstream rounds the angles to the token dtype before taking cos/sin (bf16 under autocast);
    # doing the same keeps our bf16 outputs on upstream's, not on a more exact but different model.
    angles = angles.to(x.dtype)
    angles = torch.cat([angles, angles], dim=-1)
    cos, sin = angles.cos(), angles.sin()  # (L, 2, half), broadcast over batch and heads
    y_part, x_part = x.split(half, dim=-1)
    y_part = y_part * cos[:, 0] + _rotate_half(y_part) * sin[:, 0]
    x_part = x_part * cos[:, 1] + _rotate_half(x_part) * sin[:, 1]
    return torch.cat([y_part, x_part], dim=-1)


@dataclass(frozen=True)
class RotaryPositions:
    """The positions of one token layout plus the RoPE base: what an attention layer needs."""

    positions: Tensor  # (L, 2) integer (y, x), see token_positions
    base: float

    def apply(self, x: Tensor) -> Tensor:
        return apply_rope_2d(x, self.positions, self.base)

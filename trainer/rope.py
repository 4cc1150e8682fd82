"""Rotary position embedding over patch coordinates (RoPE, base 100 as in pi3 and PRoPE).

A feature of width d is split into two halves (x1, x2) rotated pairwise: (x1 cos - x2 sin,
x1 sin + x2 cos), one frequency per pair. `inverse` rotates back (the angle negated), which PRoPE
applies to attention outputs.
"""

from __future__ import annotations

import torch
from torch import Tensor

ROPE_BASE = 100.0


def rope_angles(positions: Tensor, dim: int, base: float = ROPE_BASE) -> tuple[Tensor, Tensor]:
    """cos and sin, each (len(positions), dim // 2), for rotating `dim` features at `positions`."""
    if dim % 2:
        raise ValueError(f"rotary features need an even width, got {dim}")
    half = dim // 2
    freqs = base ** (-torch.arange(half, dtype=torch.float64, device=positions.device) / half)
    angles = positions.to(torch.float64)[:, None] * freqs[None, :]
    return angles.cos().float(), angles.sin().float()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor, inverse: bool = False) -> Tensor:
    """Rotate the last axis of x (..., S, d) by angles (S, d // 2)."""
    half = x.shape[-1] // 2
    x1, x2 = x[..., :half], x[..., half:]
    cos, sin = cos.to(x.dtype), sin.to(x.dtype)
    if inverse:
        sin = -sin
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


def patch_positions(grid: int, device: torch.device | None = None) -> tuple[Tensor, Tensor]:
    """(y, x) patch coordinates of a grid x grid image in row-major token order (x fastest)."""
    ys, xs = torch.meshgrid(torch.arange(grid, device=device), torch.arange(grid, device=device), indexing="ij")
    return ys.reshape(-1), xs.reshape(-1)


class Rope2D(torch.nn.Module):
    """2D RoPE for one view's patch tokens: first half of each head rotated by the patch row, second
    half by the patch column. Applied to queries and keys only (values and outputs untouched)."""

    def __init__(self, head_dim: int, grid: int, base: float = ROPE_BASE):
        super().__init__()
        if head_dim % 4:
            raise ValueError(f"2D RoPE needs a head width divisible by 4, got {head_dim}")
        ys, xs = patch_positions(grid)
        cy, sy = rope_angles(ys, head_dim // 2, base)
        cx, sx = rope_angles(xs, head_dim // 2, base)
        self.register_buffer("cos_y", cy, persistent=False)
        self.register_buffer("sin_y", sy, persistent=False)
        self.register_buffer("cos_x", cx, persistent=False)
        self.register_buffer("sin_x", sx, persistent=False)

    def rotate(self, t: Tensor) -> Tensor:  # (B, heads, S, head_dim), S = grid * grid
        half = t.shape[-1] // 2
        return torch.cat(
            [apply_rope(t[..., :half], self.cos_y, self.sin_y), apply_rope(t[..., half:], self.cos_x, self.sin_x)], dim=-1
        )

    # The PositionalTransform protocol of layers.Attention.
    def on_q(self, q: Tensor) -> Tensor:
        return self.rotate(q)

    def on_k(self, k: Tensor) -> Tensor:
        return self.rotate(k)

    def on_v(self, v: Tensor) -> Tensor:
        return v

    def on_o(self, o: Tensor) -> Tensor:
        return o

"""Rotary position embedding over patch coordinates (RoPE, base 100 as in pi3 and PRoPE).

Features are rotated in adjacent pairs (x[2k], x[2k+1]) by angle pos * base^(-k / (w/2)) within a
rotary section of width w; several sections (the patch row, the patch column) sit side by side in
a head. `SectionRope` rotates them all at once as one complex multiplication, which on a CPU is
four times faster than slicing halves. `inverse` rotates back (PRoPE applies it to attention
outputs).
"""

from __future__ import annotations

import torch
from torch import Tensor

ROPE_BASE = 100.0


def rope_angles(positions: Tensor, dim: int, base: float = ROPE_BASE) -> tuple[Tensor, Tensor]:
    """cos and sin, each (len(positions), dim // 2), for rotating a section of `dim` features."""
    if dim % 2:
        raise ValueError(f"rotary features need an even width, got {dim}")
    half = dim // 2
    freqs = base ** (-torch.arange(half, dtype=torch.float64, device=positions.device) / half)
    angles = positions.to(torch.float64)[:, None] * freqs[None, :]
    return angles.cos().float(), angles.sin().float()


def patch_positions(grid: int, device: torch.device | None = None) -> tuple[Tensor, Tensor]:
    """(y, x) patch coordinates of a grid x grid image in row-major token order (x fastest)."""
    ys, xs = torch.meshgrid(torch.arange(grid, device=device), torch.arange(grid, device=device), indexing="ij")
    return ys.reshape(-1), xs.reshape(-1)


class SectionRope(torch.nn.Module):
    """Equal-width rotary sections, side by side: section i (width w) is rotated by positions[i]."""

    def __init__(self, positions: list[Tensor], width: int, base: float = ROPE_BASE):
        super().__init__()
        angles = [rope_angles(pos, width, base) for pos in positions]  # each (S, w/2)
        self.register_buffer("cos", torch.cat([c for c, _ in angles], dim=-1), persistent=False)  # (S, n * w/2)
        self.register_buffer("sin", torch.cat([s for _, s in angles], dim=-1), persistent=False)

    def forward(self, x: Tensor, inverse: bool = False) -> Tensor:
        """x (..., S, n * w) -> the same, rotated."""
        pairs = x.float().unflatten(-1, (-1, 2))
        try:
            z = torch.view_as_complex(pairs)
        except RuntimeError:  # a layout view_as_complex cannot view
            z = torch.view_as_complex(pairs.contiguous())
        rot = torch.complex(self.cos.float(), -self.sin.float() if inverse else self.sin.float())
        return torch.view_as_real(z * rot).flatten(-2).to(x.dtype)


class Rope2D(torch.nn.Module):
    """2D RoPE for one view's patch tokens: the first half of each head rotated by the patch row, the
    second half by the patch column. Applied to queries and keys only (values and outputs untouched)."""

    def __init__(self, head_dim: int, grid: int, base: float = ROPE_BASE):
        super().__init__()
        if head_dim % 4:
            raise ValueError(f"2D RoPE needs a head width divisible by 4, got {head_dim}")
        ys, xs = patch_positions(grid)
        self.rope = SectionRope([ys, xs], head_dim // 2, base)

    # The PositionalTransform protocol of layers.Attention.
    def on_q(self, q: Tensor) -> Tensor:
        return self.rope(q)

    def on_k(self, k: Tensor) -> Tensor:
        return self.rope(k)

    def on_v(self, v: Tensor) -> Tensor:
        return v

    def on_o(self, o: Tensor) -> Tensor:
        return o

"""Training-time image augmentation that keeps the camera contract.

A random shift translates each view's image by (dx, dy) whole pixels, as random crops do (DrQ's
pad-and-crop), and moves the principal point with it: the pixel that now sits at (u + dx, v + dy)
shows the ray that sat at (u, v), so K' = K with cx + dx, cy + dy maps every 3D point to where its
image content went. Without the K update the ray embedding and PRoPE would be told a camera that
does not match the image. The dense targets shift with the image; the band uncovered at the border
(filled by repeating the edge pixels) has no target there, so its confidence logit is set to -inf
and the distillation gate drops it. Targets pooled to a coarser grid (losses.pooled_targets) shift
by the same offsets in their own pixels, so the offsets are then drawn in whole coarse pixels.
"""

from __future__ import annotations

import torch
from torch import Tensor

from cache_schemas.format import CONF_LOGIT


def shifted(x: Tensor, offsets: Tensor) -> Tensor:
    """x (B, V, C, H, W) with pixel (i, j) of view (b, v) taken from (i - dy, j - dx), edges
    repeated; offsets (B, V, 2) integer (dx, dy)."""
    b, v, c, h, w = x.shape
    rows = (torch.arange(h, device=x.device) - offsets[..., 1, None]).clamp(0, h - 1)  # (B, V, H)
    cols = (torch.arange(w, device=x.device) - offsets[..., 0, None]).clamp(0, w - 1)  # (B, V, W)
    x = x.gather(3, rows[:, :, None, :, None].expand(b, v, c, h, w))
    return x.gather(4, cols[:, :, None, None, :].expand(b, v, c, h, w))


def uncovered(h: int, w: int, offsets: Tensor) -> Tensor:
    """(B, V, H, W) True where `shifted` repeated an edge instead of moving a pixel."""
    i = torch.arange(h, device=offsets.device) - offsets[..., 1, None]  # (B, V, H)
    j = torch.arange(w, device=offsets.device) - offsets[..., 0, None]
    return ((i < 0) | (i >= h))[..., :, None] | ((j < 0) | (j >= w))[..., None, :]


def shift_factor(batch: dict[str, Tensor]) -> int:
    """Image pixels per target pixel: offsets are drawn in whole target pixels."""
    return batch["rgb"].shape[-2] // batch["targets"].shape[-2] if "targets" in batch else 1


def draw_offsets(n: int, views: int, max_shift: int, factor: int = 1, generator: torch.Generator | None = None) -> Tensor:
    """(n, views, 2) integer (dx, dy) in [-max_shift, max_shift], multiples of `factor`, on the CPU.
    The trainer draws them for a whole global batch and hands each rank its slice."""
    reach = max(max_shift // factor, 1)
    return factor * torch.randint(-reach, reach + 1, (n, views, 2), generator=generator)


def random_shift(batch: dict[str, Tensor], max_shift: int, generator: torch.Generator | None = None) -> dict[str, Tensor]:
    """The batch with every (sample, view) shifted by its own (dx, dy) in [-max_shift, max_shift]:
    `rgb` (B, V, 3, H, W), `targets` (B, V, 4, h, w) when present (at the image size or a divisor
    of it; the offsets are then multiples of the factor), and `K` (B, V, 3, 3)."""
    if max_shift <= 0:
        return batch
    b, v = batch["rgb"].shape[:2]
    return apply_shift(batch, draw_offsets(b, v, max_shift, shift_factor(batch), generator))


def apply_shift(batch: dict[str, Tensor], offsets: Tensor) -> dict[str, Tensor]:
    """The batch shifted by `offsets` (B, V, 2) from draw_offsets."""
    rgb = batch["rgb"]
    h, w = rgb.shape[-2:]
    factor = shift_factor(batch)
    offsets = offsets.to(rgb.device)
    out = dict(batch)
    out["rgb"] = shifted(rgb, offsets)
    K = batch["K"].clone()
    K[..., 0, 2] += offsets[..., 0].to(K.dtype)
    K[..., 1, 2] += offsets[..., 1].to(K.dtype)
    out["K"] = K
    if "targets" in batch:
        coarse = offsets // factor
        targets = shifted(batch["targets"], coarse)
        targets[:, :, CONF_LOGIT].masked_fill_(uncovered(h // factor, w // factor, coarse), float("-inf"))
        out["targets"] = targets
    return out

"""Sizes of the pi3X network, as built by `Pi3XNet`.

`Pi3XConfig.full()` is the released pi3X (yyfz/Pi3, pi3/models/pi3x.py at commit 9fa3ddb, which
builds `dinov2_vitl14_reg` from pi3/models/dinov2/hub/backbones.py); `Pi3XConfig.tiny()` keeps
every structural rule of the full network at toy widths so tests run in milliseconds on a CPU.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Pi3XConfig:
    patch_size: int = 14
    mlp_ratio: int = 4

    # DINOv2 encoder (ViT with register tokens). Its position embedding was trained for a square
    # image of `encoder_pos_size` pixels and is resized to the input's patch grid.
    encoder_dim: int = 1024
    encoder_depth: int = 24
    encoder_heads: int = 16
    encoder_registers: int = 4
    encoder_pos_size: int = 518
    encoder_layer_scale_init: float = 1.0

    # Alternating frame/global decoder; its last two blocks are concatenated (2 x decoder_dim).
    decoder_dim: int = 1024
    decoder_depth: int = 36
    decoder_heads: int = 16
    decoder_registers: int = 5
    decoder_layer_scale_init: float = 0.01
    rope_base: float = 100.0

    # Point and confidence task decoders (same shape), each followed by a conv head.
    task_dim: int = 1024
    task_depth: int = 5
    task_heads: int = 16
    task_out_dim: int = 1024

    # MoGe-style conv heads: one transposed-conv stage per entry of head_channels.
    head_channels: tuple[int, ...] = (256, 128, 64)
    head_res_blocks: int = 2
    head_res_hidden_mult: int = 2
    head_last_channels: int = 32

    def __post_init__(self) -> None:
        for dim, heads, what in (
            (self.encoder_dim, self.encoder_heads, "encoder"),
            (self.decoder_dim, self.decoder_heads, "decoder"),
            (self.task_dim, self.task_heads, "task decoder"),
        ):
            if dim % heads:
                raise ValueError(f"{what} width {dim} is not divisible by {heads} heads")
        # 2D RoPE rotates pairs inside each of the two per-axis halves of a head.
        for dim, heads, what in (
            (self.decoder_dim, self.decoder_heads, "decoder"),
            (self.task_dim, self.task_heads, "task decoder"),
        ):
            if (dim // heads) % 4:
                raise ValueError(f"{what} head width {dim // heads} is not a multiple of 4 (2D RoPE)")
        if self.decoder_depth < 2:
            raise ValueError("decoder_depth must be >= 2: the last two blocks are concatenated")
        if self.encoder_pos_size % self.patch_size:
            raise ValueError("encoder_pos_size must be a multiple of patch_size")
        # The residual conv blocks use GroupNorm(hidden // 32, hidden).
        for ch in self.head_channels:
            if (ch * self.head_res_hidden_mult) % 32:
                raise ValueError(f"head stage width {ch} x {self.head_res_hidden_mult} is not a multiple of 32")

    @property
    def encoder_pos_grid(self) -> int:
        return self.encoder_pos_size // self.patch_size

    @classmethod
    def full(cls) -> Pi3XConfig:
        return cls()

    @classmethod
    def tiny(cls) -> Pi3XConfig:
        return cls(
            encoder_dim=32,
            encoder_depth=2,
            encoder_heads=2,
            encoder_pos_size=112,
            decoder_dim=32,
            decoder_depth=4,
            decoder_heads=2,
            task_dim=32,
            task_depth=1,
            task_heads=2,
            task_out_dim=32,
            head_channels=(32, 16, 16),
            head_last_channels=8,
        )

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (tuples become lists) for the cache attributes."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

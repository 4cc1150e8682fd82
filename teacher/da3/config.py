"""Sizes of the Depth Anything 3 network, as built by `DA3Net`, and what the presets' weights are.

The four any-view presets are the official `depth_anything_3/configs/da3-{small,base,large,giant}.yaml`
of pip `depth-anything-3` 0.1.1 (ByteDance-Seed/Depth-Anything-3): a DINOv2 backbone
(`model/dinov2/dinov2.py`, `vision_transformer.py`: vit_small/base/large/giant2 at img_size 518,
patch 14, SwiGLU for vitg), a DualDPT head (`model/dualdpt.py`), a camera encoder
(`model/cam_enc.py`, CameraEnc defaults) and a camera decoder (`model/cam_dec.py`).
`DA3Config.tiny()` keeps every structural rule at toy widths so tests run in milliseconds.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from cache_schemas.errors import TeacherError

# The official presets, by our name; the Hub's config.json names them as MODEL_NAMES[preset].
PRESETS = ("small", "base", "large", "giant")
MODEL_NAMES = {preset: f"da3-{preset}" for preset in PRESETS}
# Official model names this teacher does not build (upstream's configs/ folder): a metric or
# monocular network (a DPT head with a sky head, no camera tokens) or a nested pair of networks.
UNSUPPORTED_MODEL_NAMES = ("da3metric-large", "da3mono-large", "da3nested-giant-large")
# The weights' licences (SPDX), from the Hub model cards of depth-anything/DA3-*; the code is Apache-2.0.
LICENCES = {"small": "Apache-2.0", "base": "Apache-2.0", "large": "CC-BY-NC-4.0", "giant": "CC-BY-NC-4.0"}
REPO_IDS = {
    "small": "depth-anything/DA3-SMALL",
    "base": "depth-anything/DA3-BASE",
    "large": "depth-anything/DA3-LARGE",
    "giant": "depth-anything/DA3-GIANT",
}

# Upstream's processing resolution (DepthAnything3.inference's process_res).
DEFAULT_RESOLUTION = 504
# Four times upstream's side, sixteen times its patches per view: past this a typo (an extra digit)
# would run until the device's memory ran out rather than fail here.
MAX_RESOLUTION = 4 * DEFAULT_RESOLUTION


def check_resolution(resolution: int) -> int:
    if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < 14 or resolution % 14:
        raise TeacherError(f"--da3-resolution must be a positive multiple of 14 (the patch size), got {resolution!r}")
    if resolution > MAX_RESOLUTION:
        raise TeacherError(f"--da3-resolution must be at most {MAX_RESOLUTION} (4 times upstream's {DEFAULT_RESOLUTION}), got {resolution}")
    return resolution


@dataclass(frozen=True)
class DA3Config:
    preset: str = "large"
    patch_size: int = 14

    # DINOv2 backbone (`backbone.pretrained`): alternating view-local and cross-view blocks from
    # `alt_start` on (odd blocks are cross-view), QK-norm from `qknorm_start`, 2D RoPE from
    # `rope_start`; `out_layers` feed the head, each as [local, global] features (cat_token).
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: int = 4
    ffn: str = "mlp"  # "mlp" or "swiglu" (vitg's SwiGLUFFNFused)
    out_layers: tuple[int, ...] = (11, 15, 19, 23)
    alt_start: int = 8
    qknorm_start: int = 8
    rope_start: int = 8
    cat_token: bool = True
    rope_freq: float = 100.0
    # The position embedding was trained for a square image of this many pixels.
    pos_embed_size: int = 518
    layer_scale_init: float = 1.0

    # DualDPT head: main (depth, 2 channels: log depth and confidence logit) and aux (ray) branches.
    head_features: int = 256
    head_out_channels: tuple[int, ...] = (256, 512, 1024, 1024)
    head_output_dim: int = 2
    head_features_2: int = 32
    aux_levels: int = 4
    aux_out1_conv_num: int = 5
    aux_output_dim: int = 7

    # Camera encoder (known K and pose -> camera tokens) and decoder (tokens -> pose encoding).
    cam_enc_depth: int = 4
    cam_enc_heads: int = 16
    cam_enc_mlp_ratio: int = 4
    cam_enc_layer_scale_init: float = 0.01

    def __post_init__(self) -> None:
        if self.embed_dim % self.num_heads:
            raise ValueError(f"backbone width {self.embed_dim} is not divisible by {self.num_heads} heads")
        if (self.embed_dim // self.num_heads) % 4:
            raise ValueError(f"backbone head width {self.embed_dim // self.num_heads} is not a multiple of 4 (2D RoPE)")
        if self.embed_dim % self.cam_enc_heads:
            raise ValueError(f"camera encoder width {self.embed_dim} is not divisible by {self.cam_enc_heads} heads")
        if len(self.out_layers) != 4 or len(self.head_out_channels) != 4:
            raise ValueError("the DualDPT head takes exactly 4 backbone layers and 4 stage widths")
        if sorted(self.out_layers) != list(self.out_layers) or not 0 <= self.out_layers[0] <= self.out_layers[-1] < self.depth:
            raise ValueError(f"out_layers {self.out_layers} must be increasing block indices below depth {self.depth}")
        # The reference view is chosen from the tokens entering block alt_start - 1, which must be a
        # view-local block that follows another one (upstream reads the previous local output).
        if not 2 <= self.alt_start < self.depth:
            raise ValueError(f"alt_start {self.alt_start} must be in [2, depth)")
        if self.ffn not in ("mlp", "swiglu"):
            raise ValueError(f"unknown ffn {self.ffn!r}")
        if self.pos_embed_size % self.patch_size:
            raise ValueError("pos_embed_size must be a multiple of patch_size")

    @property
    def head_dim_in(self) -> int:
        """Width of the tokens the head and the camera decoder read: [local, global] when cat_token."""
        return self.embed_dim * (2 if self.cat_token else 1)

    @property
    def pos_grid(self) -> int:
        return self.pos_embed_size // self.patch_size

    @property
    def ffn_hidden(self) -> int:
        hidden = self.embed_dim * self.mlp_ratio
        if self.ffn == "swiglu":  # SwiGLUFFNFused: 2/3 of the MLP width, rounded up to a multiple of 8
            return (int(hidden * 2 / 3) + 7) // 8 * 8
        return hidden

    @property
    def model_name(self) -> str | None:
        """The official model name (config.json's `model_name`); None for the tiny test network."""
        return MODEL_NAMES.get(self.preset)

    @property
    def licence(self) -> str | None:
        return LICENCES.get(self.preset)

    @classmethod
    def from_preset(cls, preset: str) -> DA3Config:
        if preset == "tiny":
            return cls.tiny()
        if preset not in PRESETS:
            raise ValueError(f"unknown DA3 preset {preset!r}; expected one of {', '.join(PRESETS)} (or tiny for tests)")
        return getattr(cls, preset)()

    @classmethod
    def small(cls) -> DA3Config:  # configs/da3-small.yaml: vits
        return cls(
            preset="small", embed_dim=384, depth=12, num_heads=6, out_layers=(5, 7, 9, 11), alt_start=4, qknorm_start=4, rope_start=4,
            head_features=64, head_out_channels=(48, 96, 192, 384),
        )  # fmt: skip

    @classmethod
    def base(cls) -> DA3Config:  # configs/da3-base.yaml: vitb
        return cls(
            preset="base", embed_dim=768, depth=12, num_heads=12, out_layers=(5, 7, 9, 11), alt_start=4, qknorm_start=4, rope_start=4,
            head_features=128, head_out_channels=(96, 192, 384, 768),
        )  # fmt: skip

    @classmethod
    def large(cls) -> DA3Config:  # configs/da3-large.yaml: vitl
        return cls(
            preset="large", embed_dim=1024, depth=24, num_heads=16, out_layers=(11, 15, 19, 23), alt_start=8, qknorm_start=8, rope_start=8,
            head_features=256, head_out_channels=(256, 512, 1024, 1024),
        )  # fmt: skip

    @classmethod
    def giant(cls) -> DA3Config:  # configs/da3-giant.yaml: vitg (its GS head and adapter are not built)
        return cls(
            preset="giant", embed_dim=1536, depth=40, num_heads=24, ffn="swiglu", out_layers=(19, 27, 33, 39), alt_start=13,
            qknorm_start=13, rope_start=13, head_features=256, head_out_channels=(256, 512, 1024, 1024),
        )  # fmt: skip

    @classmethod
    def tiny(cls) -> DA3Config:
        """Every structural rule of the presets (alternating attention, QK-norm, RoPE, cat_token,
        reference-view selection, camera tokens) at toy widths; an odd alt_start as in giant."""
        return cls(
            preset="tiny", embed_dim=32, depth=6, num_heads=2, out_layers=(2, 3, 4, 5), alt_start=3, qknorm_start=3, rope_start=3,
            pos_embed_size=112, head_features=16, head_out_channels=(8, 16, 32, 32), head_features_2=8, cam_enc_depth=1, cam_enc_heads=2,
        )  # fmt: skip

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (tuples become lists) for the cache attributes."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

"""Sizes of the MoGe-2 network, read from a checkpoint's `model_config` (or a preset of one).

A MoGe-2 checkpoint carries its own architecture: `model_config` is the keyword arguments of
upstream's `MoGeModel.__init__` (microsoft/MoGe, moge/model/v2.py): an `encoder` (a DINOv2 backbone
by hub name), a shared `neck` and the `points_head` / `mask_head` / `normal_head` (ConvStacks, moge/
model/modules.py), a `scale_head` (MLP), `remap_output` and `num_tokens_range`. `ModelConfigArgs`
and its parts are that dict's schema (cache_schemas/validation.py: one-line errors, unknown keys
refused); what a schema cannot say field by field (the backbone's depth, how the neck and heads
connect) is checked right after. `MoGe2Config` is the result, normalised (scalars that upstream
broadcasts become per-level tuples), and keeps the dict itself for the cache attributes and for
writing a checkpoint in the released layout.

PRESETS are the four released architectures for --random-init. `vitl-normal` and `vitl` follow
upstream's configs/train/v2.json; the `vitb-normal` / `vits-normal` widths are not published
anywhere we could read (no checkpoint here), so those two presets are our reconstruction at the
released parameter counts (104M, 35M): v2.json's layout with the encoder's output width chosen to
give that count. A checkpoint always builds from its own `model_config`, never from a preset, so a
preset that differs from the released file changes nothing it loads.
`tiny()` keeps every structural rule at toy widths for tests.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BeforeValidator, Field

from cache_schemas.errors import G3VLAError, TeacherError
from cache_schemas.validation import NonNegative, Positive, parse, schema, validated

T = TypeVar("T")

PATCH_SIZE = 14


@dataclass(frozen=True)
class BackboneSpec:
    """A DINOv2 ViT as upstream's moge/model/dinov2/hub/backbones.py builds it (pretrained=False)."""

    dim: int
    depth: int
    heads: int
    registers: int = 0
    img_size: int = 518  # the position table is for a square image of this many pixels
    mlp_ratio: float = 4.0
    interpolate_antialias: bool = False
    interpolate_offset: float = 0.1
    layer_scale: bool = True  # init_values=1.0 upstream: every block has ls1/ls2 gammas

    @property
    def pos_grid(self) -> int:
        return self.img_size // PATCH_SIZE


def _reg(spec: BackboneSpec) -> BackboneSpec:
    return BackboneSpec(spec.dim, spec.depth, spec.heads, registers=4, interpolate_antialias=True, interpolate_offset=0.0)


_VITS, _VITB, _VITL = BackboneSpec(384, 12, 6), BackboneSpec(768, 12, 12), BackboneSpec(1024, 24, 16)
# Upstream's hub names. ViT-g uses a SwiGLU FFN, which no MoGe-2 release uses; it is not built.
BACKBONES: dict[str, BackboneSpec] = {
    "dinov2_vits14": _VITS,
    "dinov2_vitb14": _VITB,
    "dinov2_vitl14": _VITL,
    "dinov2_vits14_reg": _reg(_VITS),
    "dinov2_vitb14_reg": _reg(_VITB),
    "dinov2_vitl14_reg": _reg(_VITL),
    # Ours, for tests only: no upstream code builds it.
    "g3vla_tiny14": BackboneSpec(32, 2, 2, img_size=112),
}

# A head that is not built: the cache holds no normals.
SKIPPED_HEADS = ("normal_head",)


# The released models' most tokens (resolution level 9 of num_tokens_range [1200, 3600]) times 16,
# four times the side: past this a typo would run until the device's memory ran out.
RELEASED_MAX_TOKENS = 3600
MAX_NUM_TOKENS = 16 * RELEASED_MAX_TOKENS


def check_num_tokens(num_tokens: int) -> int:
    if isinstance(num_tokens, bool) or not isinstance(num_tokens, int) or num_tokens < 1:
        raise TeacherError(f"--moge2-num-tokens must be a positive integer, got {num_tokens!r}")
    if num_tokens > MAX_NUM_TOKENS:
        raise TeacherError(
            f"--moge2-num-tokens must be at most {MAX_NUM_TOKENS} (16 times the released models' {RELEASED_MAX_TOKENS}), got {num_tokens}"
        )
    return num_tokens


class ModelConfigError(TeacherError):
    """`model_config` is not a MoGe-2 architecture this code builds."""


Width = Positive
Resampling = Literal["conv_transpose", "bilinear", "nearest"]  # upstream's pixel_shuffle and pooling kinds are not built
Norm = Literal["group_norm", "layer_norm", "instance_norm", "none"]
Activation = Literal["relu", "leaky_relu", "silu", "elu"]
Remap = Literal["linear", "sinh", "exp", "sinh_exp"]
BackboneName = Literal[tuple(BACKBONES)]


def _one_or_list(one: Any, many: Any) -> BeforeValidator:
    """A field upstream takes as one value or as a list: each form is parsed as its own type, so an
    error says what is wrong with the form written."""
    return BeforeValidator(lambda value: validated(many if isinstance(value, list) else one, value))


def _per_level(item: Any) -> Any:
    """One `item` that upstream repeats for every level, or a list that it zips with the levels."""
    return Annotated[item | tuple[item, ...], _one_or_list(item, tuple[item, ...])]


LevelWidths = _per_level(Width | None)  # None: no 1x1 conv at that level
LevelResamplers = _per_level(Resampling)
LevelBlockCounts = _per_level(NonNegative)
# The last N blocks, or block indices.
IntermediateLayers = Annotated[Positive | tuple[NonNegative, ...], _one_or_list(Positive, tuple[NonNegative, ...])]


@schema
@dataclass(frozen=True)
class EncoderArgs:
    """upstream's DINOv2Encoder arguments (moge/model/modules.py)."""

    backbone: BackboneName
    intermediate_layers: IntermediateLayers
    dim_out: Width


@schema
@dataclass(frozen=True)
class ConvStackArgs:
    """upstream's ConvStack arguments (moge/model/modules.py), as a model_config writes them."""

    dim_in: LevelWidths
    dim_res_blocks: Annotated[tuple[Width, ...], Field(min_length=1)]  # one per level
    dim_out: LevelWidths
    resamplers: LevelResamplers  # between levels: one fewer than levels
    dim_times_res_block_hidden: Positive = 1
    num_res_blocks: LevelBlockCounts = 1
    res_block_in_norm: Norm = "layer_norm"
    res_block_hidden_norm: Norm = "group_norm"
    activation: Activation = "relu"


@schema
@dataclass(frozen=True)
class MLPArgs:
    """upstream's MLP arguments: the widths from input to output."""

    dims: Annotated[tuple[Width, ...], Field(min_length=2)]


@schema
@dataclass(frozen=True)
class ModelConfigArgs:
    """`model_config`: exactly the arguments of upstream's MoGeModel.__init__ (moge/model/v2.py),
    whose defaults these are. Upstream warns about any other key and ignores it; here it is an
    error, since an argument this code does not know may change the network."""

    encoder: EncoderArgs
    neck: ConvStackArgs
    points_head: ConvStackArgs | None = None
    mask_head: ConvStackArgs | None = None
    normal_head: ConvStackArgs | None = None
    scale_head: MLPArgs | None = None
    remap_output: Remap = "linear"
    num_tokens_range: tuple[Width, Width] = (1200, 3600)


def _levels(value: T | tuple[T, ...], count: int, what: str) -> tuple[T, ...]:
    """A per-level field as upstream reads it: a list zipped with the levels (entries past the last
    are unused), one value repeated."""
    if not isinstance(value, tuple):
        return (value,) * count
    if len(value) < count:
        raise ModelConfigError(f"{what} is {json.dumps(list(value))}; expected at least {count} entries (or one value for all)")
    return value[:count]


@dataclass(frozen=True)
class ConvStackConfig:
    """upstream's ConvStack arguments, one entry per level (len(dim_res_blocks) levels)."""

    dim_in: tuple[int | None, ...]
    dim_res_blocks: tuple[int, ...]
    dim_out: tuple[int | None, ...]
    resamplers: tuple[str, ...]  # one fewer than levels
    num_res_blocks: tuple[int, ...]
    dim_times_res_block_hidden: int = 1
    res_block_in_norm: str = "layer_norm"
    res_block_hidden_norm: str = "group_norm"
    activation: str = "relu"

    @classmethod
    def from_args(cls, args: ConvStackArgs, what: str) -> ConvStackConfig:
        """The parsed arguments per level; `what` names the stack in an error."""
        n = len(args.dim_res_blocks)
        config = cls(
            dim_in=_levels(args.dim_in, n, f"{what}.dim_in"),
            dim_res_blocks=args.dim_res_blocks,
            dim_out=_levels(args.dim_out, n, f"{what}.dim_out"),
            resamplers=_levels(args.resamplers, n - 1, f"{what}.resamplers"),
            num_res_blocks=_levels(args.num_res_blocks, n, f"{what}.num_res_blocks"),
            dim_times_res_block_hidden=args.dim_times_res_block_hidden,
            res_block_in_norm=args.res_block_in_norm,
            res_block_hidden_norm=args.res_block_hidden_norm,
            activation=args.activation,
        )
        group_norm = "group_norm" in (config.res_block_in_norm, config.res_block_hidden_norm)
        for i, dim in enumerate(config.dim_res_blocks):
            hidden = dim * config.dim_times_res_block_hidden
            if config.num_res_blocks[i] and group_norm and (dim % 32 or hidden % 32):
                raise ModelConfigError(f"{what}: level {i} width {dim} does not divide into GroupNorm groups of 32")
        return config

    @property
    def levels(self) -> int:
        return len(self.dim_res_blocks)

    def out_channels(self) -> int:
        """Channels of the last level's output."""
        return self.dim_out[-1] if self.dim_out[-1] is not None else self.dim_res_blocks[-1]


@dataclass(frozen=True)
class MoGe2Config:
    model_config: Mapping[str, Any]  # the checkpoint's dict (a deep copy), JSON-able
    backbone: str
    intermediate_layers: tuple[int, ...]  # indices of the blocks whose outputs are taken
    encoder_dim_out: int
    neck: ConvStackConfig
    points_head: ConvStackConfig
    mask_head: ConvStackConfig
    scale_head: tuple[int, ...]
    remap_output: str
    num_tokens_range: tuple[int, int]
    has_normal_head: bool

    @property
    def backbone_spec(self) -> BackboneSpec:
        return BACKBONES[self.backbone]

    @classmethod
    def from_model_config(cls, raw: Any, where: str = "model_config") -> MoGe2Config:
        """Check a checkpoint's `model_config`: its form by its schema, then the wiring upstream's
        forward assumes; raises ModelConfigError, one line naming `where` and the problem."""
        _refuse_moge1(raw, where)
        try:
            args = parse(ModelConfigArgs, raw, where)
        except G3VLAError as err:
            raise ModelConfigError(str(err)) from None
        layer_ids = _layer_ids(args.encoder, where)
        for head in ("points_head", "mask_head", "scale_head"):
            if getattr(args, head) is None:
                raise ModelConfigError(f"{where}: no {head}; the moge2 teacher needs the points, mask and scale heads")
        neck = ConvStackConfig.from_args(args.neck, f"{where}: neck")
        points = ConvStackConfig.from_args(args.points_head, f"{where}: points_head")
        mask = ConvStackConfig.from_args(args.mask_head, f"{where}: mask_head")
        if args.normal_head is not None:
            ConvStackConfig.from_args(args.normal_head, f"{where}: normal_head")
        _check_wiring(args, neck, {"points_head": (points, 3), "mask_head": (mask, 1)}, where)
        return cls(
            model_config=json.loads(json.dumps(raw)),
            backbone=args.encoder.backbone,
            intermediate_layers=layer_ids,
            encoder_dim_out=args.encoder.dim_out,
            neck=neck,
            points_head=points,
            mask_head=mask,
            scale_head=args.scale_head.dims,
            remap_output=args.remap_output,
            num_tokens_range=args.num_tokens_range,
            has_normal_head=args.normal_head is not None,
        )

    @classmethod
    def preset(cls, name: str) -> MoGe2Config:
        if name not in PRESETS:
            raise ModelConfigError(f"unknown MoGe-2 preset {name!r}; expected one of {', '.join(PRESETS)}")
        return cls.from_model_config(PRESETS[name])

    @classmethod
    def tiny(cls) -> MoGe2Config:
        return cls.from_model_config(TINY)

    def default_num_tokens(self, resolution_level: int = 9) -> int:
        """upstream infer's token count for a resolution level in [0, 9] (9, the most, by default)."""
        low, high = self.num_tokens_range
        return int(low + (resolution_level / 9) * (high - low))

    def matches_preset(self, name: str) -> bool:
        """Whether this is the preset's architecture: the same backbone and the same heads (the
        widths of vits/vitb are our reconstruction, so they are not compared)."""
        preset = MoGe2Config.preset(name)
        return (preset.backbone, preset.has_normal_head) == (self.backbone, self.has_normal_head)

    def preset_name(self) -> str | None:
        """The preset (or "tiny") whose model_config this is exactly; None for any other."""
        named = {**PRESETS, "tiny": TINY}
        return next((name for name, raw in named.items() if json.loads(json.dumps(raw)) == dict(self.model_config)), None)

    def as_dict(self) -> dict[str, Any]:
        return copy.deepcopy(dict(self.model_config))


def _refuse_moge1(raw: Any, where: str) -> None:
    """MoGe-1 (moge/model/v1.py) names its backbone as `encoder`, with dim_proj/dim_upsample and one
    head, no neck and no scale head: said as such rather than as its first unknown key."""
    if isinstance(raw, Mapping) and (isinstance(raw.get("encoder"), str) or "neck" not in raw):
        raise ModelConfigError(
            f"{where} is a MoGe-1 architecture (encoder={raw.get('encoder')!r}, keys {sorted(raw)}); "
            "the moge2 teacher needs a MoGe-2 checkpoint (Ruicheng/moge-2-*)"
        )


def _layer_ids(encoder: EncoderArgs, where: str) -> tuple[int, ...]:
    """The blocks the encoder reads: upstream's count N is the last N blocks; indices must be
    ascending, the order upstream emits them in."""
    depth = BACKBONES[encoder.backbone].depth
    layers = encoder.intermediate_layers
    if isinstance(layers, int) and layers <= depth:
        return tuple(range(depth - layers, depth))
    if isinstance(layers, tuple) and layers and all(i < depth for i in layers) and list(layers) == sorted(set(layers)):
        return layers
    shown = json.dumps(layers if isinstance(layers, int) else list(layers))
    raise ModelConfigError(f"{where}: encoder.intermediate_layers is {shown}, not valid for {depth} blocks")


def _check_wiring(args: ModelConfigArgs, neck: ConvStackConfig, heads: dict[str, tuple[ConvStackConfig, int]], where: str) -> None:
    """What upstream's forward assumes: 5 neck levels fed by the token grid (+2 uv channels) and then
    the uv map alone; each head (with its output channels) reads every neck level; the scale head
    reads the backbone's class token."""
    dim_out = args.encoder.dim_out
    if neck.levels != 5:
        raise ModelConfigError(f"{where}: neck has {neck.levels} levels; MoGe-2's forward feeds 5")
    if neck.dim_in[0] != dim_out + 2 or any(d != 2 for d in neck.dim_in[1:]):
        raise ModelConfigError(
            f"{where}: neck.dim_in is {json.dumps(list(neck.dim_in))}; expected [{dim_out + 2}, 2, 2, 2, 2] (features + uv, then uv)"
        )
    neck_out = [d if o is None else o for d, o in zip(neck.dim_res_blocks, neck.dim_out)]
    for name, (head, channels) in heads.items():
        widths = [r if d is None else d for d, r in zip(head.dim_in, head.dim_res_blocks)]  # None: no input conv
        if head.levels != 5 or widths != neck_out:
            raise ModelConfigError(f"{where}: {name}.dim_in is {json.dumps(list(head.dim_in))}; the neck gives {neck_out}")
        if head.out_channels() != channels:
            raise ModelConfigError(f"{where}: {name} outputs {head.out_channels()} channels, expected {channels}")
    dims, width = args.scale_head.dims, BACKBONES[args.encoder.backbone].dim
    if dims[0] != width or dims[-1] != 1:
        raise ModelConfigError(f"{where}: scale_head.dims is {json.dumps(list(dims))}; expected [{width}, ..., 1]")


def _stack(dim_in: list, dims: list[int], dim_out: list, num_res_blocks: list[int]) -> dict[str, Any]:
    return {
        "dim_in": dim_in,
        "dim_out": dim_out,
        "dim_res_blocks": dims,
        "num_res_blocks": num_res_blocks,
        "res_block_in_norm": "none",
        "res_block_hidden_norm": "none",
        "resamplers": ["conv_transpose", "conv_transpose", "conv_transpose", "bilinear"],
    }


def _model_config(backbone: str, layers: list[int], dim: int, widths: list[int], normal: bool) -> dict[str, Any]:
    """The layout of upstream's configs/train/v2.json at other widths."""
    spec = BACKBONES[backbone]
    config: dict[str, Any] = {
        "encoder": {"backbone": backbone, "intermediate_layers": layers, "dim_out": dim},
        "neck": _stack([dim + 2, 2, 2, 2, 2], [dim, *widths], None, [0, 2, 2, 2, 0]),
        "points_head": _stack([dim, *widths], [dim, *widths], [None, None, None, None, 3], [0, 1, 1, 1, 0]),
        "mask_head": _stack([dim, *widths], [dim, *widths], [None, None, None, None, 1], [0, 1, 1, 1, 0]),
        "scale_head": {"dims": [spec.dim, spec.dim, spec.dim, 1]},
        "remap_output": "exp",
        "num_tokens_range": [1200, 3600],
    }
    if normal:
        config["normal_head"] = _stack([dim, *widths], [dim, *widths], [None, None, None, None, 3], [0, 1, 1, 1, 0])
        order = ("encoder", "neck", "points_head", "normal_head", "mask_head", "scale_head", "remap_output", "num_tokens_range")
        config = {k: config[k] for k in order}
    return config


PRESETS: dict[str, dict[str, Any]] = {
    "vitl-normal": _model_config("dinov2_vitl14", [5, 11, 17, 23], 1024, [256, 128, 64, 32], normal=True),
    "vitl": _model_config("dinov2_vitl14", [5, 11, 17, 23], 1024, [256, 128, 64, 32], normal=False),
    # Reconstructed: v2.json's layout with the encoder width chosen so that the parameter count is
    # the released one (104M, 35M; ours 104.3M, 35.0M); the real files may differ in widths.
    "vitb-normal": _model_config("dinov2_vitb14", [2, 5, 8, 11], 512, [256, 128, 64, 32], normal=True),
    "vits-normal": _model_config("dinov2_vits14", [2, 5, 8, 11], 128, [256, 128, 64, 32], normal=True),
}
DEFAULT_PRESET = "vitl-normal"  # upstream's default MoGe-2 model

TINY: dict[str, Any] = {
    "encoder": {"backbone": "g3vla_tiny14", "intermediate_layers": [0, 1], "dim_out": 32},
    "neck": _stack([34, 2, 2, 2, 2], [32, 16, 16, 8, 8], None, [0, 1, 1, 1, 0]),
    "points_head": _stack([32, 16, 16, 8, 8], [32, 16, 16, 8, 8], [None, None, None, None, 3], [0, 1, 1, 0, 0]),
    "mask_head": _stack([32, 16, 16, 8, 8], [32, 16, 16, 8, 8], [None, None, None, None, 1], [0, 1, 0, 0, 0]),
    "scale_head": {"dims": [32, 16, 1]},
    "remap_output": "exp",
    "num_tokens_range": [16, 64],
}

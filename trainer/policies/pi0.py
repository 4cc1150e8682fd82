"""`pi0`: LeRobot's PI0 with the geometric module between the SigLIP tower and the projector.

PaliGemma embeds an image as projector(vision_tower(image)). Here every view is encoded by the
SigLIP tower first, the views are fused (fusion.py), and only then does each fused view go through
PaliGemma's own multi-modal projector into PI0's prefix. PI0's `embed_image` hook is replaced by the
identity, since the image tokens it receives are already projected; everything after it (the
prefix with the language tokens, the action expert, the flow-matching loss, `sample_actions`) is
LeRobot's `PI0Pytorch` unchanged, and L_act is LeRobot's PI0Policy.forward reduction (mean over
the chunk and the real action dimensions).

Weights: `--pretrained PATH` is a LeRobot PI0 folder (config.json, model.safetensors), loaded with
LeRobot's own key fixes; the tokenizer is PaliGemma's, from PATH or the local Hugging Face cache.
Nothing is downloaded. Tests build a reduced-size PI0 from LeRobot's classes with random weights
(`reduced_size`): LeRobot hard-codes its two Gemma variants and the SigLIP so400m tower, so the
context manager swaps the variant table and shrinks the vision config while LeRobot builds.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Literal

import torch
from torch import Tensor, nn

from cache_schemas.errors import G3VLAError
from cache_schemas.validation import Positive, schema
from trainer.data_spec import DataSpec
from trainer.fusion import GeometricModule, GeometryConfig
from trainer.point_head import PointHead, PointHeadConfig
from trainer.policies.base import G3Policy, images_to_unit_range, padded
from trainer.text import ByteTokenizer, HFTokenizer

PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"


@schema
@dataclass(frozen=True)
class ReducedSize:
    """A small PI0 for CPU tests: Gemma widths/depths for both towers and a small SigLIP."""

    width: Positive = 64
    depth: Positive = 2
    mlp_dim: Positive = 128
    expert_width: Positive = 64
    expert_mlp_dim: Positive = 128
    head_dim: Positive = 16
    vision_width: Positive = 64
    vision_depth: Positive = 2
    vision_heads: Positive = 4
    vision_mlp_dim: Positive = 128


@schema
@dataclass(frozen=True)
class PI0Options:
    pretrained: Path | None = None
    random_init: bool = False  # tests and benchmarks only
    reduced: ReducedSize | None = None
    paligemma_variant: Literal["gemma_2b", "gemma_300m"] = "gemma_2b"
    action_expert_variant: Literal["gemma_2b", "gemma_300m"] = "gemma_300m"
    dtype: Literal["bfloat16", "float32"] = "bfloat16"
    tokenizer_max_length: Positive = 48


@contextlib.contextmanager
def reduced_size(size: ReducedSize):
    """While active, LeRobot's PI0Pytorch builds with `size` instead of gemma_2b / gemma_300m / so400m."""
    from lerobot.policies.pi0 import modeling_pi0

    get_config, paligemma_cls = modeling_pi0.get_gemma_config, modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma
    # LeRobot's joint attention hard-codes 8 heads, so both towers keep 8 heads of `head_dim`.
    vlm = modeling_pi0.GemmaConfig(
        width=size.width, depth=size.depth, mlp_dim=size.mlp_dim, num_heads=8, num_kv_heads=1, head_dim=size.head_dim
    )
    expert = modeling_pi0.GemmaConfig(
        width=size.expert_width, depth=size.depth, mlp_dim=size.expert_mlp_dim, num_heads=8, num_kv_heads=1, head_dim=size.head_dim
    )

    def small_paligemma(config):
        vc = config.vision_config
        vc.hidden_size, vc.num_hidden_layers = size.vision_width, size.vision_depth
        vc.num_attention_heads, vc.intermediate_size = size.vision_heads, size.vision_mlp_dim
        vc.projection_dim = config.text_config.hidden_size
        return paligemma_cls(config)

    modeling_pi0.get_gemma_config = lambda variant: vlm if variant == "gemma_2b" else expert
    modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma = small_paligemma
    try:
        yield
    finally:
        modeling_pi0.get_gemma_config, modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma = get_config, paligemma_cls


def _precomputed_image_tokens(tokens: Tensor) -> Tensor:
    return tokens


class PI0G3Policy(G3Policy):
    name = "pi0"

    def __init__(self, spec: DataSpec, options: PI0Options, geometry: GeometryConfig, point_head: PointHeadConfig):
        super().__init__()
        from lerobot.policies.pi0 import modeling_pi0

        self.spec, self.options = spec, options
        self.num_views = spec.num_views
        if options.pretrained is None and not options.random_init:
            raise G3VLAError(
                "--policy pi0 needs --pretrained PATH (a LeRobot PI0 checkpoint folder); "
                "random weights only with the recipe's pi0.random_init"
            )
        config = self._config(options, spec)
        logging.getLogger("lerobot").setLevel(logging.ERROR)
        with reduced_size(options.reduced) if options.reduced else contextlib.nullcontext():
            self.pi0 = modeling_pi0.PI0Pytorch(config)
        self.pi0_config = config
        if options.pretrained is not None:
            self._load_pretrained(Path(options.pretrained))
        paligemma = self.pi0.paligemma_with_expert.paligemma
        self.pi0.paligemma_with_expert.embed_image = _precomputed_image_tokens
        vision = paligemma.config.vision_config
        grid = vision.image_size // vision.patch_size
        self.geometry = GeometricModule(vision.hidden_size, geometry, grid, spec.image_size)
        self.point_head = PointHead(vision.hidden_size, point_head, grid, spec.image_size)
        self.tokenizer = self._tokenizer(options)

    @staticmethod
    def _config(options: PI0Options, spec: DataSpec):
        from lerobot.policies.pi0.configuration_pi0 import PI0Config

        if options.pretrained is not None:
            from lerobot.configs import PreTrainedConfig

            path = Path(options.pretrained)
            if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
                raise G3VLAError(f"--pretrained {path}: expected a LeRobot PI0 folder with config.json and model.safetensors")
            try:
                config = PreTrainedConfig.from_pretrained(str(path), local_files_only=True)
            except Exception as exc:  # noqa: BLE001 -- any parse failure is the user's file
                raise G3VLAError(f"--pretrained {path}: cannot read config.json ({type(exc).__name__})") from None
            if getattr(config, "type", None) != "pi0":
                raise G3VLAError(f"--pretrained {path} holds a '{getattr(config, 'type', '?')}' policy, not pi0")
            config.chunk_size = spec.chunk_size
            config.n_action_steps = min(config.n_action_steps, spec.chunk_size)
        else:
            config = PI0Config(
                paligemma_variant=options.paligemma_variant,
                action_expert_variant=options.action_expert_variant,
                dtype=options.dtype,
                chunk_size=spec.chunk_size,
                n_action_steps=spec.chunk_size,
                tokenizer_max_length=options.tokenizer_max_length,
            )
        if spec.state_dim > config.max_state_dim or spec.action_dim > config.max_action_dim:
            raise G3VLAError(
                f"state {spec.state_dim} / action {spec.action_dim} exceed pi0's "
                f"max_state_dim {config.max_state_dim} / max_action_dim {config.max_action_dim}"
            )
        if tuple(config.image_resolution) != (spec.image_size, spec.image_size):
            raise G3VLAError(f"pi0 expects {config.image_resolution} images; the cache holds {spec.image_size}x{spec.image_size}")
        return config

    def _load_pretrained(self, path: Path) -> None:
        from lerobot.policies.pi0.modeling_pi0 import PI0Policy
        from safetensors.torch import load_file

        state = load_file(str(path / "model.safetensors"))
        # LeRobot's own key fixes (it reads only self.model's expert config), then PI0Policy's
        # "model." prefix removed: the weights go into the PI0Pytorch it wraps.
        state = PI0Policy._fix_pytorch_state_dict_keys(SimpleNamespace(model=self.pi0), state, self.pi0.config)
        state = {k.removeprefix("model."): v for k, v in state.items()}
        missing, unexpected = self.pi0.load_state_dict(state, strict=False)
        missing = [k for k in missing if not k.endswith("lm_head.weight")]  # tied to the token embedding
        if missing or unexpected:
            raise G3VLAError(
                f"--pretrained {path}: {len(missing)} missing and {len(unexpected)} unexpected weights (e.g. {(missing or unexpected)[0]})"
            )

    @staticmethod
    def _tokenizer(options: PI0Options):
        if options.pretrained is None:
            return ByteTokenizer(options.tokenizer_max_length)  # random weights: any ids in the vocabulary do
        path = Path(options.pretrained)
        local = any((path / f).is_file() for f in ("tokenizer.json", "tokenizer.model", "tokenizer_config.json"))
        return HFTokenizer(path if local else PALIGEMMA_TOKENIZER, options.tokenizer_max_length)

    # -- the interface ----------------------------------------------------------------------------

    def shard_units(self) -> list[nn.Module]:
        """SigLIP's encoder layers, the geometric module and the point head. Not the Gemma layers:
        LeRobot's PI0 calls their attention and MLP submodules directly (modeling_pi0's layer loop),
        past the layer's forward, where FSDP gathers a unit, so they stay in the root unit."""
        tower = self.pi0.paligemma_with_expert.paligemma.model.vision_tower
        layers = [m for m in tower.modules() if type(m).__name__.endswith("EncoderLayer")]
        return [*layers, self.geometry, self.point_head]

    def encode_views(self, rgb: Tensor) -> Tensor:
        b, v = rgb.shape[:2]
        tower = self.pi0.paligemma_with_expert.paligemma.model.vision_tower
        tokens = tower(images_to_unit_range(rgb.flatten(0, 1))).last_hidden_state
        return tokens.reshape(b, v, *tokens.shape[1:])

    def project(self, fused: Tensor) -> list[Tensor]:
        """Fused SigLIP tokens -> PaliGemma image tokens, one (B, N, width) tensor per view."""
        projector = self.pi0.paligemma_with_expert.paligemma.model.multi_modal_projector
        projected = projector(fused)
        return [projected[:, v] for v in range(projected.shape[1])]

    def flow_draws(self, n: int) -> dict[str, Tensor]:
        """Noise over pi0's max_action_dim: the padded dimensions enter x_t too."""
        noise = self.pi0.sample_noise((n, self.spec.chunk_size, self.pi0_config.max_action_dim), "cpu")
        return {"noise": noise, "time": self.pi0.sample_time(n, "cpu")}

    def action_errors(self, fused: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """LeRobot's per-element losses, averaged over the dataset's action dimensions (the padded
        ones carry no signal)."""
        images = self.project(fused)
        img_masks = [batch["valid"][:, v] for v in range(len(images))]
        state = padded(batch["state"], self.pi0_config.max_state_dim)
        actions = padded(batch["actions"], self.pi0_config.max_action_dim)
        losses = self.pi0(images, img_masks, batch["tokens"], batch["token_mask"], state, actions, batch["noise"], batch["time"])
        return losses[:, :, : self.spec.action_dim].float().mean(dim=-1)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """`noise` (B, chunk, action_dim), drawn by LeRobot when not given; padded with zeros to
        pi0's max_action_dim (the padded action dimensions carry no signal)."""
        fused = self.geometry(self.encode_views(batch["rgb"]), batch["K"], batch["c2w"], batch["valid"])
        images = self.project(fused)
        img_masks = [batch["valid"][:, v] for v in range(len(images))]
        state = padded(batch["state"], self.pi0_config.max_state_dim)
        if noise is not None:
            noise = padded(noise.to(state.device, state.dtype), self.pi0_config.max_action_dim)
        actions = self.pi0.sample_actions(images, img_masks, batch["tokens"], batch["token_mask"], state, noise=noise)
        return actions[:, :, : self.spec.action_dim]

"""`small`: a compact pi0-like policy that trains on a CPU.

Vision: `stem` "patch" is a ViT patchify (patch 14 on 224 x 224: 16 x 16 tokens per view);
"conv" is a convolutional stem (a `stem_patch` x `stem_patch` patchify convolution, as ConvNeXt's
stem, then a stride-2 3x3 convolution per further channel count and a last one to the width),
which learns from few demonstrations faster than a from-scratch patchify and gives a coarser grid
(224 / 8 / 2^2 = 7 x 7 with the defaults), so every later attention is cheaper. Either way the tokens tile the whole 224 x 224
image in a square grid, which is all the ray embedding, PRoPE and the point head assume. Then
learned positions and `depth` pre-norm blocks. Prefix: as pi0's PaliGemma does with its image and text tokens, a transformer over the
fused image tokens of the valid views and the task text (bidirectional, padding masked). Action
expert: pi0's flow matching (x_t = t noise + (1 - t) actions, target u = noise -
actions, t ~ Beta(1.5, 1) * 0.999 + 0.001 with lerobot's own sampler, sinusoidal time embedding
mixed with the noisy actions by an MLP); its tokens are a state token and the action chunk, which
attend to each other (the state token only to itself, as in pi0) and cross-attend to the prefix's
output.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from cache_schemas.validation import Positive, schema
from trainer.data_spec import DataSpec
from trainer.fusion import GeometricModule, GeometryConfig
from trainer.layers import Block, CrossBlock
from trainer.losses import flow_matching_errors
from trainer.point_head import PointHead, PointHeadConfig
from trainer.policies.base import G3Policy, images_to_unit_range
from trainer.text import ByteTokenizer

# pi0's flow-matching constants (lerobot PI0Config defaults).
TIME_ALPHA, TIME_BETA, TIME_SCALE, TIME_OFFSET = 1.5, 1.0, 0.999, 0.001
MIN_PERIOD, MAX_PERIOD = 4e-3, 4.0


@schema
@dataclass(frozen=True)
class SmallConfig:
    width: Positive = 96
    depth: Positive = 6
    heads: Positive = 3
    prefix_depth: Positive = 4
    expert_width: Positive = 96
    expert_depth: Positive = 4
    expert_heads: Positive = 3
    text_length: Positive = 48
    patch: Positive = 14
    stem: Literal["patch", "conv"] = "patch"  # ViT patchify, or a small convolutional stem
    stem_patch: Positive = 8
    stem_channels: tuple[Positive, ...] = (32, 64)


class ConvStem(nn.Module):
    """A `patch` x `patch` patchify convolution to channels[0], then a stride-2 3x3 convolution per
    further channel count and a last one to `width` (GroupNorm and GELU between): a grid of
    image_size / (patch * 2^len(channels))."""

    def __init__(self, width: int, channels: tuple[int, ...], patch: int, image_size: int):
        super().__init__()
        if not channels:
            raise ValueError("conv stem: stem_channels is empty")
        stride = patch * 2 ** len(channels)
        if image_size % stride:
            raise ValueError(f"conv stem: image size {image_size} is not a multiple of its total stride {stride}")
        self.grid = image_size // stride
        layers: list[nn.Module] = [nn.Conv2d(3, channels[0], patch, stride=patch)]
        for c_in, c in zip(channels, (*channels[1:], width)):
            layers += [nn.GroupNorm(8 if c_in % 8 == 0 else 1, c_in), nn.GELU(), nn.Conv2d(c_in, c, 3, stride=2, padding=1)]
        self.layers = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:  # (B, 3, H, W) -> (B, width, grid, grid)
        return self.layers(x)


class ViT(nn.Module):
    def __init__(self, width: int, depth: int, heads: int, image_size: int, cfg: SmallConfig):
        super().__init__()
        if cfg.stem == "conv":
            self.patch_embed = ConvStem(width, tuple(cfg.stem_channels), cfg.stem_patch, image_size)
            self.grid = self.patch_embed.grid
        else:
            self.patch_embed = nn.Conv2d(3, width, kernel_size=cfg.patch, stride=cfg.patch)
            self.grid = image_size // cfg.patch
        self.pos = nn.Parameter(torch.randn(self.grid * self.grid, width) * 0.02)
        self.blocks = nn.ModuleList(Block(width, heads) for _ in range(depth))
        self.norm = nn.LayerNorm(width)

    def forward(self, x: Tensor) -> Tensor:  # (B, 3, H, W) in [-1, 1] -> (B, N, width)
        x = self.patch_embed(x).flatten(2).transpose(1, 2) + self.pos
        for block in self.blocks:
            x = block(x)
        return self.norm(x)


class Prefix(nn.Module):
    """Image tokens of every view plus the task text, through `depth` bidirectional blocks."""

    def __init__(self, spec: DataSpec, width: int, cfg: SmallConfig, vocab: int):
        super().__init__()
        self.view_embed = nn.Parameter(torch.randn(spec.num_views, 1, width) * 0.02)
        self.text_embed = nn.Embedding(vocab, width)
        self.text_pos = nn.Parameter(torch.randn(cfg.text_length, width) * 0.02)
        self.blocks = nn.ModuleList(Block(width, cfg.heads) for _ in range(cfg.prefix_depth))
        self.norm = nn.LayerNorm(width)

    def forward(self, fused: Tensor, valid: Tensor, tokens: Tensor, token_mask: Tensor) -> tuple[Tensor, Tensor]:
        """-> prefix tokens (B, V*N + L, width) and their key mask (B, 1, 1, V*N + L)."""
        b, v, n, _ = fused.shape
        images = (fused + self.view_embed).reshape(b, v * n, -1)
        text = self.text_embed(tokens) + self.text_pos[: tokens.shape[1]]
        mask = torch.cat([valid.repeat_interleave(n, dim=1), token_mask], dim=1)
        mask = (mask | ~mask.any(dim=1, keepdim=True))[:, None, None, :]  # nothing valid: attend to all, stay finite
        x = torch.cat([images, text], dim=1)
        for block in self.blocks:
            x = block(x, mask=mask)
        return self.norm(x), mask


class FlowExpert(nn.Module):
    forward_methods = ("velocity",)  # called instead of forward: FSDP must gather for it (distributed.shard)

    def __init__(self, spec: DataSpec, context_dim: int, cfg: SmallConfig):
        super().__init__()
        w = cfg.expert_width
        self.context_in = nn.Linear(context_dim, w)
        self.state_in = nn.Linear(spec.state_dim, w)
        self.action_in = nn.Linear(spec.action_dim, w)
        self.time_mlp_in = nn.Linear(2 * w, w)
        self.time_mlp_out = nn.Linear(w, w)
        self.action_pos = nn.Parameter(torch.randn(spec.chunk_size, w) * 0.02)
        self.blocks = nn.ModuleList(CrossBlock(w, cfg.expert_heads, w) for _ in range(cfg.expert_depth))
        self.norm = nn.LayerNorm(w)
        self.action_out = nn.Linear(w, spec.action_dim)
        # pi0's suffix mask: the state token sees itself; action tokens see the state and each other.
        t = spec.chunk_size
        mask = torch.ones(1 + t, 1 + t, dtype=torch.bool)
        mask[0, 1:] = False
        self.register_buffer("suffix_mask", mask, persistent=False)

    def velocity(self, context: Tensor, context_mask: Tensor, state: Tensor, x_t: Tensor, time: Tensor) -> Tensor:
        from lerobot.policies.common.vla_utils import create_sinusoidal_pos_embedding

        w = self.action_in.out_features
        temb = create_sinusoidal_pos_embedding(time, w, min_period=MIN_PERIOD, max_period=MAX_PERIOD, device=time.device).to(x_t.dtype)
        a = self.action_in(x_t)
        a = self.time_mlp_out(torch.nn.functional.silu(self.time_mlp_in(torch.cat([a, temb[:, None].expand_as(a)], dim=-1))))
        x = torch.cat([self.state_in(state)[:, None], a + self.action_pos], dim=1)
        context = self.context_in(context)
        for block in self.blocks:
            x = block(x, context, self_mask=self.suffix_mask, context_mask=context_mask)
        return self.action_out(self.norm(x[:, 1:]))


class SmallPolicy(G3Policy):
    name = "small"

    def __init__(self, spec: DataSpec, config: SmallConfig, geometry: GeometryConfig, point_head: PointHeadConfig):
        super().__init__()
        self.spec, self.config = spec, config
        self.num_views = spec.num_views
        self.tokenizer = ByteTokenizer(config.text_length)
        self.vision = ViT(config.width, config.depth, config.heads, spec.image_size, config)
        grid = self.vision.grid
        self.geometry = GeometricModule(config.width, geometry, grid, spec.image_size)
        self.point_head = PointHead(config.width, point_head, grid, spec.image_size)
        self.prefix = Prefix(spec, config.width, config, ByteTokenizer.vocab_size)
        self.expert = FlowExpert(spec, config.width, config)

    def encode_views(self, rgb: Tensor) -> Tensor:
        b, v = rgb.shape[:2]
        tokens = self.vision(images_to_unit_range(rgb.flatten(0, 1)))
        return tokens.reshape(b, v, *tokens.shape[1:])

    def flow_draws(self, n: int) -> dict[str, Tensor]:
        from lerobot.policies.common.flow_matching import sample_noise, sample_time_beta

        noise = sample_noise((n, self.spec.chunk_size, self.spec.action_dim), "cpu")
        time = sample_time_beta(n, "cpu", alpha=TIME_ALPHA, beta=TIME_BETA, scale=TIME_SCALE, offset=TIME_OFFSET)
        return {"noise": noise, "time": time}

    def action_errors(self, fused: Tensor, batch: dict[str, Tensor]) -> Tensor:
        actions, noise, time = batch["actions"], batch["noise"], batch["time"]
        x_t = time[:, None, None] * noise + (1 - time[:, None, None]) * actions
        context, mask = self.prefix(fused, batch["valid"], batch["tokens"], batch["token_mask"])
        velocity = self.expert.velocity(context, mask, batch["state"], x_t, time)
        return flow_matching_errors(velocity, noise, actions)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], num_steps: int = 10, noise: Tensor | None = None) -> Tensor:
        """Euler integration of the velocity field from t = 1 (`noise`, (B, chunk, action_dim), drawn
        here when not given) to t = 0 (normalised actions)."""
        fused = self.geometry(self.encode_views(batch["rgb"]), batch["K"], batch["c2w"], batch["valid"])
        context, mask = self.prefix(fused, batch["valid"], batch["tokens"], batch["token_mask"])
        b = fused.shape[0]
        x = (
            noise.to(fused.device, fused.dtype)
            if noise is not None
            else torch.randn(b, self.spec.chunk_size, self.spec.action_dim, device=fused.device)
        )
        dt = -1.0 / num_steps
        for k in range(num_steps):
            t = torch.full((b,), 1.0 + k * dt, device=fused.device)
            x = x + dt * self.expert.velocity(context, mask, batch["state"], x, t)
        return x

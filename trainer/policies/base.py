"""The interface every policy implements, and the forward pass they share.

    encode_views(rgb (B, V, 3, H, W) uint8)          -> patch tokens (B, V, N, D)
    geometry(tokens, K, c2w, valid)                   -> fused tokens (B, V, N, D)   fusion.py
    flow_draws(n)                                     -> {"noise", "time"} of n samples, on the CPU
    action_errors(fused, batch)                       -> flow-matching error per chunk step (B, T)
    point_head(fused)                                 -> (B, V, 3, H, W)             point_head.py

A policy names its geometric parameters (ray embedding, fusion with PRoPE, point head): stage 1 of
the curriculum trains only those. The point head is training-only: `inference_state_dict` leaves it
out.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from trainer.fusion import GeometricModule
from trainer.point_head import PointHead

GEOMETRY_PREFIXES = ("geometry.", "point_head.")


@dataclass
class PolicyOutput:
    action_errors: Tensor  # (B, T) flow-matching error per chunk step (losses.action_loss averages it)
    points: Tensor | None  # (B, V, 3, H, W) ray_x, ray_y, log_z; None when not asked for


class G3Policy(nn.Module):
    name = "base"
    geometry: GeometricModule
    point_head: PointHead
    num_views: int
    tokenizer: object

    def encode_views(self, rgb: Tensor) -> Tensor:
        raise NotImplementedError

    def flow_draws(self, n: int) -> dict[str, Tensor]:
        """Flow-matching noise and time for n samples, drawn on the CPU from torch's global
        generator. The trainer draws them for a whole global batch and hands each rank its
        slice, so a sample's draws do not depend on the rank that trains it."""
        raise NotImplementedError

    def action_errors(self, fused: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """(B, T) from batch["noise"] and batch["time"]."""
        raise NotImplementedError

    def forward(self, batch: dict[str, Tensor], with_points: bool = True) -> PolicyOutput:
        """`batch` carries its flow draws ("noise", "time"); drawn here when it does not."""
        if "noise" not in batch:
            draws = self.flow_draws(batch["rgb"].shape[0])
            batch = {**batch, **{k: v.to(batch["rgb"].device) for k, v in draws.items()}}
        tokens = self.encode_views(batch["rgb"])
        fused = self.geometry(tokens, batch["K"], batch["c2w"], batch["valid"])
        errors = self.action_errors(fused, batch)
        points = self.point_head(fused) if with_points else None
        return PolicyOutput(action_errors=errors, points=points)

    @staticmethod
    def is_geometry(name: str) -> bool:
        return name.startswith(GEOMETRY_PREFIXES)

    def inference_state_dict(self) -> dict[str, Tensor]:
        return inference_weights(self.state_dict())

    def shard_units(self) -> list[nn.Module]:
        """The modules FSDP shards as units (each gathered whole for its own forward): here the
        policy's parts; a large policy names its transformer layers."""
        return list(self.children())


def inference_weights(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """A policy's weights without the training-only point head."""
    return {k: v for k, v in state.items() if not k.startswith("point_head.")}


def images_to_unit_range(rgb: Tensor) -> Tensor:
    """uint8 (..., 3, H, W) -> float in [-1, 1] (SigLIP's input range)."""
    return rgb.float().div(127.5).sub(1.0)


def padded(x: Tensor, dim: int) -> Tensor:
    """Zero-pad the last axis to `dim` (pi0's max_state_dim / max_action_dim)."""
    if x.shape[-1] > dim:
        raise ValueError(f"feature of width {x.shape[-1]} exceeds the policy's {dim}")
    return torch.nn.functional.pad(x, (0, dim - x.shape[-1]))

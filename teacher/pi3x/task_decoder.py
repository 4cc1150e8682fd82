"""The transformer that turns decoder features into one task's features (points or confidence).

Follows yyfz/Pi3 @ 9fa3ddb, pi3/models/layers/transformer_head.py (`TransformerDecoder` with
need_project=True): Linear in, RoPE blocks without QK norm or LayerScale, Linear out.
"""

from __future__ import annotations

from torch import Tensor, nn

from .block import TransformerBlock
from .config import Pi3XConfig
from .rope import RotaryPositions


class TaskDecoder(nn.Module):
    def __init__(self, config: Pi3XConfig) -> None:
        super().__init__()
        self.projects = nn.Linear(2 * config.decoder_dim, config.task_dim)
        self.blocks = nn.ModuleList(
            TransformerBlock(config.task_dim, config.task_heads, config.mlp_ratio, qk_norm=False, layer_scale=None)
            for _ in range(config.task_depth)
        )
        self.linear_out = nn.Linear(config.task_dim, config.task_out_dim)

    def forward(self, features: Tensor, rope: RotaryPositions) -> Tensor:
        x = self.projects(features)
        for block in self.blocks:
            x = block(x, rope)
        return self.linear_out(x)

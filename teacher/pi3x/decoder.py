"""The 36-block pi3X decoder over one frame's tokens.

Follows yyfz/Pi3 @ 9fa3ddb, pi3/models/pi3x.py (`Pi3X.decode` without the multimodal pose
injection) with blocks from pi3/models/layers/block.py (`BlockRope`: QK norm, LayerScale, RoPE).

Upstream alternates frame attention (even blocks, each view its own sequence) and global attention
(odd blocks, all N views of a sample in one sequence). We run every frame as its own sample
(N = 1), where the two kinds attend to the same tokens, so every block sees (B, L, dim) and a frame's
output cannot depend on the other frames of its batch.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .block import TransformerBlock
from .config import Pi3XConfig
from .rope import RotaryPositions


class Decoder(nn.ModuleList):
    """A plain list of blocks, so its keys are `decoder.<i>.*` as in the checkpoint."""

    def __init__(self, config: Pi3XConfig) -> None:
        super().__init__(
            TransformerBlock(
                config.decoder_dim,
                config.decoder_heads,
                config.mlp_ratio,
                qk_norm=True,
                layer_scale=config.decoder_layer_scale_init,
            )
            for _ in range(config.decoder_depth)
        )

    def forward(self, tokens: Tensor, rope: RotaryPositions) -> Tensor:
        """tokens (B, L, dim) with registers first -> (B, L, 2 * dim): last two blocks' outputs."""
        before_last = tokens
        for block in self:
            before_last, tokens = tokens, block(tokens, rope)
        return torch.cat([before_last, tokens], dim=-1)

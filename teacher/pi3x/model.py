"""Pi3XNet: the parts of pi3X the cache needs, with the released checkpoint's key names.

Follows yyfz/Pi3 @ 9fa3ddb, pi3/models/pi3x.py (`Pi3X.__init__`, `forward`, `encode`, `decode`,
`forward_head`) with no multimodal conditions. Built: `encoder`, `decoder`, `register_token`,
`point_decoder`, `point_head`, `conf_decoder`, `conf_head`. Not built (see checkpoint.py):
the camera decoder/head, the metric token/decoder/head and the multimodal depth/ray/pose modules.
Without conditions upstream adds nothing from the multimodal modules (their masks are all false),
so these outputs equal upstream's. The ImageNet normalisation is a constant here, not a buffer.

Every frame is its own sequence (upstream's N = 1), so frames in a batch are independent.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import Pi3XConfig
from .conv_head import ConvHead
from .decoder import Decoder
from .encoder import DinoV2Encoder
from .rope import RotaryPositions, token_positions
from .task_decoder import TaskDecoder

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Pi3XNet(nn.Module):
    def __init__(self, config: Pi3XConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = DinoV2Encoder(config)
        self.decoder = Decoder(config)
        self.register_token = nn.Parameter(torch.zeros(1, 1, config.decoder_registers, config.decoder_dim))
        self.point_decoder = TaskDecoder(config)
        self.point_head = ConvHead(config, out_channels=(2, 1))  # xy, z
        self.conf_decoder = TaskDecoder(config)
        self.conf_head = ConvHead(config, out_channels=(1,))  # confidence logit

    def forward(self, images: Tensor) -> Tensor:
        """images (B, 3, H, W) in [0, 1], H and W multiples of the patch size -> (B, 4, H, W).

        Channels: raw xy (2), raw log z before clamp and exp (1), confidence logit (1); see
        outputs.py. Under autocast the transformers run in the autocast dtype and the conv heads in
        fp32, as upstream.
        """
        batch, _, height, width = images.shape
        patch = self.config.patch_size
        if height % patch or width % patch:
            raise ValueError(f"image size {height}x{width} is not a multiple of the patch size {patch}")
        grid_h, grid_w = height // patch, width // patch

        mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
        patches = self.encoder((images - mean) / std)

        registers = self.register_token[0].expand(batch, -1, -1)
        tokens = torch.cat([registers, patches], dim=1)
        num_registers = registers.shape[1]
        rope = RotaryPositions(token_positions(grid_h, grid_w, num_registers, images.device), self.config.rope_base)
        features = self.decoder(tokens, rope)

        point_tokens = self.point_decoder(features, rope)[:, num_registers:]
        conf_tokens = self.conf_decoder(features, rope)[:, num_registers:]
        with torch.autocast(device_type=images.device.type, enabled=False):
            xy, log_z = self.point_head(point_tokens.float(), grid_h, grid_w)
            (conf,) = self.conf_head(conf_tokens.float(), grid_h, grid_w)
        return torch.cat([xy, log_z, conf], dim=1)

"""What the four raw output channels of `Pi3XNet` mean, and how upstream turns them into points.

Follows yyfz/Pi3 @ 9fa3ddb, pi3/models/pi3x.py (`Pi3X.forward_head`): the point head's first output
is xy (2 channels), its second is z (1 channel); z is clamped at 15 and exponentiated, and the local
point is (xy * exp(z), exp(z)). The confidence head's output is a logit. Upstream then multiplies by
a metric scale from a separate head, which the cache does not use.

Pi3XNet's output channels are therefore (x of xy, y of xy, log z, confidence logit), the cache's
(ray_x, ray_y, log_z, conf_logit).
"""

from __future__ import annotations

import torch
from torch import Tensor

# exp(15) ~ 3.3e6: upstream's guard against overflow of the depth exponential.
LOG_Z_MAX = 15.0


def local_points(raw: Tensor) -> Tensor:
    """(B, 4, H, W) raw outputs -> (B, 3, H, W) camera-frame points (x, y, z), pi3X's own scale."""
    xy = raw[:, 0:2]
    z = torch.exp(raw[:, 2:3].clamp(max=LOG_Z_MAX))
    return torch.cat([xy * z, z], dim=1)

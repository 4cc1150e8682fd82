"""One robot observation in the camera contract's canonical form (docs/design.md, "The camera contract").

This is what a policy acts on, whoever produced it: the policy server decodes it from the wire
(serving/protocol.py checks every field), a rollout client reads it from the simulator, a test
builds it from a dataset frame. Per camera: the upright pinhole image (any size), its K (pixel
centres at +0.5) and its camera-to-world pose in OpenCV axes; then the robot state and the task
text. A policy turns it into model inputs with the conventions of the cache it was trained on
(trainer/transforms.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

# Wire keys of simulator ground truth (a scripted policy's privileged input), kept in `privileged`.
PRIVILEGED_PREFIX = "observation/privileged/"

# Every pixel, every channel, of an image that shows nothing: a camera withheld from the policy at
# evaluation (evaluation/withhold.py) and every view of a blind policy (trainer/transforms.py). Its K
# and pose stay the camera's true ones, so only what the image shows is taken away.
MID_GREY = 128


@dataclass(frozen=True)
class Observation:
    images: dict[str, np.ndarray]  # camera -> (H, W, 3) uint8, the upright pinhole view
    intrinsics: dict[str, np.ndarray]  # camera -> (3, 3) K of that image
    extrinsics: dict[str, np.ndarray]  # camera -> (4, 4) camera-to-world, OpenCV axes
    state: np.ndarray  # (state_dim,) float, as the dataset records it (not normalised)
    prompt: str
    # Simulator ground truth under `observation/privileged/...` (full wire keys), sent by a LIBERO
    # client only when the policy's metadata says `privileged: True` (the scripted policy); empty else.
    privileged: dict[str, Any] = field(default_factory=dict)

"""DA3Net: the parts of Depth Anything 3 the cache needs, with the released checkpoint's names.

Follows depth_anything_3/model/da3.py (DepthAnything3Net.forward, _process_depth_head,
_process_camera_estimation) of pip depth-anything-3 0.1.1. Built: `backbone`, `head` (DualDPT; its
aux ray branch is loaded but not run), `cam_enc` (known cameras in) and `cam_dec` (the field of
view out, for rays when no K is known). Not built: the giant preset's `gs_head` and `gs_adapter`
(3D Gaussians), upstream's ray-based pose (use_ray_pose) and exported features.

Mixed precision as upstream: the camera encoder, the head and the camera decoder run outside
autocast, in fp32; only the backbone runs in the autocast dtype.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .backbone import DinoV2
from .camera import CameraDec, CameraEnc, intrinsics_from_pose_encoding
from .config import DA3Config
from .dualdpt import DualDPT

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# DualDPT.forward processes at most this many view-images at once (its chunk_size), for memory.
HEAD_CHUNK = 8


@dataclass(frozen=True)
class DA3Output:
    log_depth: Tensor  # (B, S, H, W): the depth head's pre-activation; upstream's depth is its exp
    conf_logit: Tensor  # (B, S, H, W): the confidence pre-activation; upstream's depth_conf is exp + 1
    intrinsics: Tensor | None  # (B, S, 3, 3) predicted K at (H, W), when asked for


class DA3Net(nn.Module):
    def __init__(self, config: DA3Config) -> None:
        super().__init__()
        self.config = config
        self.backbone = DinoV2(config)
        self.head = DualDPT(config)
        self.cam_dec = CameraDec(config)
        self.cam_enc = CameraEnc(config)

    def normalise(self, images: Tensor) -> Tensor:
        """[0, 1] images -> ImageNet-normalised, as upstream's InputProcessor."""
        mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype, device=images.device).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=images.dtype, device=images.device).view(3, 1, 1)
        return (images - mean) / std

    def forward(
        self, x: Tensor, w2c: Tensor | None = None, intrinsics: Tensor | None = None, predict_intrinsics: bool = False
    ) -> DA3Output:
        """x (B, S, 3, H, W) ImageNet-normalised, H and W multiples of the patch size.

        With `w2c` (B, S, 4, 4) world-to-camera (OpenCV, normalised as camera.normalise_extrinsics)
        and `intrinsics` (B, S, 3, 3) at (H, W), the views' camera tokens come from the camera
        encoder (upstream's forward with extrinsics and intrinsics); without, from the learned
        camera token, with the reference view chosen among 3 or more views.
        """
        B, S, _, H, W = x.shape
        patch = self.config.patch_size
        if H % patch or W % patch:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {patch}")
        cam_token = None
        if w2c is not None:
            if intrinsics is None:
                raise ValueError("camera conditioning needs intrinsics with the extrinsics")
            with torch.autocast(device_type=x.device.type, enabled=False):
                cam_token = self.cam_enc(w2c.float(), intrinsics.float(), (H, W))
        feats = self.backbone(x, cam_token=cam_token)
        with torch.autocast(device_type=x.device.type, enabled=False):
            patches = [f.float().flatten(0, 1) for f, _ in feats]
            logits = torch.cat([self.head([p[i : i + HEAD_CHUNK] for p in patches], H, W) for i in range(0, B * S, HEAD_CHUNK)]).unflatten(
                0, (B, S)
            )
            K = intrinsics_from_pose_encoding(self.cam_dec(feats[-1][1].float()), (H, W)) if predict_intrinsics else None
        return DA3Output(log_depth=logits[:, :, 0], conf_logit=logits[:, :, 1], intrinsics=K)

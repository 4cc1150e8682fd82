"""DA3's camera encoder and decoder, and the pose encoding between them and cameras.

Follows depth_anything_3/model/cam_enc.py (CameraEnc), cam_dec.py (CameraDec) and
model/utils/transform.py (extri_intri_to_pose_encoding, pose_encoding_to_extri_intri,
mat_to_quat, quat_to_mat). The pose encoding of a view is [t (3), quaternion xyzw (4), fov_h,
fov_w] of its camera-to-world pose in the frame's normalised world (see normalise_extrinsics).
Only fx and fy enter it: the encoder assumes a centred principal point.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .blocks import Block, Mlp
from .config import DA3Config


def affine_inverse(A: Tensor) -> Tensor:
    """Inverse of rigid 4x4 transforms (..., 4, 4) (utils/geometry.py)."""
    R, T, P = A[..., :3, :3], A[..., :3, 3:], A[..., 3:, :]
    return torch.cat([torch.cat([R.mT, -R.mT @ T], dim=-1), P], dim=-2)


def _sqrt_positive_part(x: Tensor) -> Tensor:
    return torch.where(x > 0, torch.sqrt(x), torch.zeros_like(x))


def mat_to_quat(matrix: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) -> quaternions (..., 4), xyzw, real part non-negative."""
    batch = matrix.shape[:-2]
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = torch.unbind(matrix.reshape(batch + (9,)), dim=-1)
    q_abs = _sqrt_positive_part(
        torch.stack([1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22], dim=-1)
    )
    candidates = torch.stack(
        [
            torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    )
    floor = torch.tensor(0.1).to(dtype=q_abs.dtype, device=q_abs.device)
    candidates = candidates / (2.0 * q_abs[..., None].max(floor))
    rijk = candidates[F.one_hot(q_abs.argmax(dim=-1), num_classes=4) > 0.5, :].reshape(batch + (4,))
    xyzw = rijk[..., [1, 2, 3, 0]]
    return torch.where(xyzw[..., 3:4] < 0, -xyzw, xyzw)


def pose_encoding(c2w: Tensor, intrinsics: Tensor, image_size: tuple[int, int]) -> Tensor:
    """(B, S, 4, 4) camera-to-world, (B, S, 3, 3) K at `image_size` (H, W) -> (B, S, 9)."""
    H, W = image_size
    quat = mat_to_quat(c2w[:, :, :3, :3])
    fov_h = 2 * torch.atan((H / 2) / intrinsics[..., 1, 1])
    fov_w = 2 * torch.atan((W / 2) / intrinsics[..., 0, 0])
    return torch.cat([c2w[:, :, :3, 3], quat, fov_h[..., None], fov_w[..., None]], dim=-1).float()


def intrinsics_from_pose_encoding(encoding: Tensor, image_size: tuple[int, int]) -> Tensor:
    """(B, S, 9) -> (B, S, 3, 3) K at `image_size` (H, W), principal point at the image centre."""
    H, W = image_size
    fy = (H / 2.0) / torch.clamp(torch.tan(encoding[..., 7] / 2.0), 1e-6)
    fx = (W / 2.0) / torch.clamp(torch.tan(encoding[..., 8] / 2.0), 1e-6)
    K = torch.zeros(encoding.shape[:2] + (3, 3), device=encoding.device)
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = fx, fy, W / 2, H / 2, 1.0
    return K


def normalise_extrinsics(w2c: Tensor) -> Tensor:
    """(B, S, 4, 4) world-to-camera -> the same cameras in the first view's frame, translations
    divided by the median distance of the camera centres from the first (at least 0.1).

    What upstream's DepthAnything3._normalize_extrinsics (api.py) does to known poses before the
    network sees them, per frame here: upstream takes one median over its whole (one-frame)
    batch, torch.median's lower middle value for an even count.
    """
    out = w2c @ affine_inverse(w2c[:, :1])
    dists = affine_inverse(out)[..., :3, 3].norm(dim=-1)  # (B, S)
    median = torch.clamp(dists.median(dim=1).values, min=1e-1)
    out[..., :3, 3] = out[..., :3, 3] / median[:, None, None]
    return out


class CameraEnc(nn.Module):
    """`cam_enc`: known cameras -> one token per view, attending across the frame's views."""

    def __init__(self, config: DA3Config) -> None:
        super().__init__()
        dim = config.embed_dim
        self.trunk = nn.Sequential(
            *(
                Block(dim, config.cam_enc_heads, config.cam_enc_mlp_ratio, config.cam_enc_layer_scale_init, ln_eps=1e-5)
                for _ in range(config.cam_enc_depth)
            )
        )
        self.token_norm = nn.LayerNorm(dim)
        self.trunk_norm = nn.LayerNorm(dim)
        self.pose_branch = Mlp(9, dim // 2, dim)

    def forward(self, w2c: Tensor, intrinsics: Tensor, image_size: tuple[int, int]) -> Tensor:
        """(B, S, 4, 4) world-to-camera, (B, S, 3, 3) K at `image_size` -> (B, S, C)."""
        tokens = self.token_norm(self.pose_branch(pose_encoding(affine_inverse(w2c), intrinsics, image_size)))
        return self.trunk_norm(self.trunk(tokens))


class CameraDec(nn.Module):
    """`cam_dec`: a view's camera token -> its pose encoding (only the field of view is used here)."""

    def __init__(self, config: DA3Config) -> None:
        super().__init__()
        dim = config.head_dim_in
        self.backbone = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU())
        self.fc_t = nn.Linear(dim, 3)
        self.fc_qvec = nn.Linear(dim, 4)
        self.fc_fov = nn.Sequential(nn.Linear(dim, 2), nn.ReLU())

    def forward(self, token: Tensor) -> Tensor:
        B, S = token.shape[:2]
        feat = self.backbone(token.reshape(B * S, -1)).float()
        return torch.cat(
            [self.fc_t(feat).reshape(B, S, 3), self.fc_qvec(feat).reshape(B, S, 4), self.fc_fov(feat).reshape(B, S, 2)], dim=-1
        )

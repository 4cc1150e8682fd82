"""PRoPE: projective positional encoding for attention across calibrated views (Li et al. 2025,
arXiv 2507.10496; reference code github.com/liruilong940607/prope, `prope/per_img_camera.py`).

Each view has P = lift(K_norm) . w2c (image <- world), with K normalised by the image size
([[fx/W, 0, cx/W - 0.5], [0, fy/H, cy/H - 0.5], [0, 0, 1]]) and w2c the inverse of the cache's c2w.
The head dimension is split: the first half in 4-wide blocks, each transformed by a 4x4 matrix; the
next quarter RoPE over the patch column; the last quarter RoPE over the patch row (base 100).
Queries get P^T, keys and values P^-1, the attention output P (and the inverse rotation), so every
score involves P_i P_j^-1 and nothing depends on the world frame.

Padded (invalid) views get an invertible placeholder camera here; the caller masks them out of
attention as keys (fusion.py).
"""

from __future__ import annotations

from functools import lru_cache

import torch
from torch import Tensor

from trainer.rope import SectionRope, patch_positions


def normalise_intrinsics(K: Tensor, width: int, height: int) -> Tensor:
    Kn = torch.zeros_like(K)
    Kn[..., 0, 0] = K[..., 0, 0] / width
    Kn[..., 1, 1] = K[..., 1, 1] / height
    Kn[..., 0, 2] = K[..., 0, 2] / width - 0.5
    Kn[..., 1, 2] = K[..., 1, 2] / height - 0.5
    Kn[..., 2, 2] = 1.0
    return Kn


def invert_normalised_intrinsics(Kn: Tensor) -> Tensor:
    """Inverse of an upper-triangular pinhole K with zero skew, in closed form."""
    fx, fy, cx, cy = Kn[..., 0, 0], Kn[..., 1, 1], Kn[..., 0, 2], Kn[..., 1, 2]
    inv = torch.zeros_like(Kn)
    inv[..., 0, 0] = 1 / fx
    inv[..., 1, 1] = 1 / fy
    inv[..., 0, 2] = -cx / fx
    inv[..., 1, 2] = -cy / fy
    inv[..., 2, 2] = 1.0
    return inv


def lift(M: Tensor) -> Tensor:
    """3x3 -> 4x4 with a 1 in the corner."""
    out = torch.zeros(*M.shape[:-2], 4, 4, dtype=M.dtype, device=M.device)
    out[..., :3, :3] = M
    out[..., 3, 3] = 1.0
    return out


def invert_rigid(T: Tensor) -> Tensor:
    """Inverse of a rigid 4x4 (rotation or reflection plus translation): [R^T, -R^T t]."""
    R, t = T[..., :3, :3], T[..., :3, 3:]
    out = torch.zeros_like(T)
    out[..., :3, :3] = R.transpose(-1, -2)
    out[..., :3, 3:] = -R.transpose(-1, -2) @ t
    out[..., 3, 3] = 1.0
    return out


def placeholder_cameras(K: Tensor, c2w: Tensor, valid: Tensor | None, width: int, height: int) -> tuple[Tensor, Tensor]:
    """Replace the cameras of invalid views by a centred camera at the origin (invertible, finite)."""
    if valid is None:
        return K, c2w
    K0 = torch.tensor([[width, 0.0, width / 2], [0.0, height, height / 2], [0.0, 0.0, 1.0]], dtype=K.dtype, device=K.device)
    eye = torch.eye(4, dtype=c2w.dtype, device=c2w.device)
    v = valid[..., None, None]
    return torch.where(v, K, K0), torch.where(v, c2w, eye)


def projection_matrices(K: Tensor, c2w: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """P = lift(K_norm) . w2c and its inverse c2w . lift(K_norm^-1), each (..., 4, 4)."""
    Kn = normalise_intrinsics(K, width, height)
    P = lift(Kn) @ invert_rigid(c2w)
    P_inv = c2w @ lift(invert_normalised_intrinsics(Kn))
    return P, P_inv


@lru_cache(maxsize=16)
def _rope(grid: int, width: int, views: int, device: torch.device) -> SectionRope:
    """Patch-column then patch-row rotation for `views` views' tokens, view-major."""
    ys, xs = patch_positions(grid)
    return SectionRope([xs.repeat(views), ys.repeat(views)], width).to(device)


def _apply_blocks(x: Tensor, M: Tensor) -> Tensor:
    """x (B, heads, V * N, d) with d % 4 == 0; each 4-wide block of view v's tokens multiplied by M[:, v]."""
    b, h, s, d = x.shape
    v = M.shape[1]
    blocks = x.reshape(b, h, v, s // v, d // 4, 4)
    out = torch.einsum("bvij,bhvnkj->bhvnki", M.to(x.dtype), blocks)
    return out.reshape(b, h, s, d)


class PRoPE:
    """The positional transform of one cross-view attention call (layers.PositionalTransform).

    Tokens are ordered view-major, each view's N = grid * grid patches in row-major order.
    `use_cameras=False` keeps only the patch RoPE (the no-PRoPE ablation: same attention, no camera).
    """

    def __init__(
        self, K: Tensor, c2w: Tensor, valid: Tensor | None, *, grid: int, head_dim: int, image_size: int, use_cameras: bool = True
    ):
        if head_dim % 8:
            raise ValueError(f"PRoPE needs a head width divisible by 8, got {head_dim}")
        self.views = K.shape[1]
        self.d_proj = head_dim // 2
        self.d_rope = head_dim // 4
        self.use_cameras = use_cameras
        if use_cameras:
            K, c2w = placeholder_cameras(K.float(), c2w.float(), valid, image_size, image_size)
            self.P, self.P_inv = projection_matrices(K, c2w, image_size, image_size)
        self.rope = _rope(grid, self.d_rope, self.views, K.device)

    def _apply(self, t: Tensor, M: Tensor | None, inverse: bool) -> Tensor:
        a = self.d_proj
        proj = _apply_blocks(t[..., :a], M) if M is not None else t[..., :a]
        return torch.cat([proj, self.rope(t[..., a:], inverse=inverse)], dim=-1)

    def on_q(self, q: Tensor) -> Tensor:
        return self._apply(q, self.P.transpose(-1, -2) if self.use_cameras else None, inverse=False)

    def on_k(self, k: Tensor) -> Tensor:
        return self._apply(k, self.P_inv if self.use_cameras else None, inverse=False)

    def on_v(self, v: Tensor) -> Tensor:
        return self._apply(v, self.P_inv if self.use_cameras else None, inverse=False)

    def on_o(self, o: Tensor) -> Tensor:
        return self._apply(o, self.P if self.use_cameras else None, inverse=True)

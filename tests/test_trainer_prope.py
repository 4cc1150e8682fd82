"""PRoPE and the fusion it sits in: world-frame invariance, camera permutation, padded views.

The fusion module is tested with every weight random and LayerScale 1, so that the ray embedding
and both attention layers act at full strength (at initialisation they are nearly the identity,
which would make the invariances hold trivially).
"""

from __future__ import annotations

import math

import pytest
import torch

from trainer.fusion import GeometricModule, GeometryConfig
from trainer.layers import Attention
from trainer.prope import PRoPE

GRID, SIZE, DIM, HEADS = 4, 56, 32, 2  # 4 x 4 patches of 14 pixels; head width 16


def rotation(axis: torch.Tensor, angle: float) -> torch.Tensor:
    axis = axis / axis.norm()
    k = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def rigid(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = rotation(torch.randn(3, generator=g, dtype=torch.float64), float(torch.rand(1, generator=g)) * 3)
    T[:3, 3] = torch.randn(3, generator=g, dtype=torch.float64)
    return T


def cameras(b: int, v: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    K = torch.zeros(b, v, 3, 3, dtype=torch.float64)
    K[..., 0, 0] = SIZE * (0.7 + 0.4 * torch.rand(b, v, generator=g, dtype=torch.float64))
    K[..., 1, 1] = SIZE * (0.7 + 0.4 * torch.rand(b, v, generator=g, dtype=torch.float64))
    K[..., 0, 2] = SIZE * (0.4 + 0.2 * torch.rand(b, v, generator=g, dtype=torch.float64))
    K[..., 1, 2] = SIZE * (0.4 + 0.2 * torch.rand(b, v, generator=g, dtype=torch.float64))
    K[..., 2, 2] = 1
    c2w = torch.stack([torch.stack([rigid(seed * 100 + 10 * i + j) for j in range(v)]) for i in range(b)])
    c2w[0, -1, :3, 0] *= -1  # one mirrored camera (det R = -1), as a flipped stored image has
    return K.float(), c2w.float()


def full_strength_fusion(config: GeometryConfig | None = None) -> GeometricModule:
    config = config or GeometryConfig(heads=HEADS, mlp_ratio=2.0)
    torch.manual_seed(0)
    m = GeometricModule(DIM, config, grid=GRID, image_size=SIZE).double()
    with torch.no_grad():
        for name, p in m.named_parameters():
            if name.endswith("gamma"):
                p.fill_(1.0)
            elif "ray_embedding" in name:
                p.normal_(0, 0.2)
    return m.eval()


def tokens(b: int, v: int, seed: int = 1) -> torch.Tensor:
    return torch.randn(b, v, GRID * GRID, DIM, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def fuse(m, x, K, c2w, valid=None):
    valid = torch.ones(x.shape[:2], dtype=torch.bool) if valid is None else valid
    with torch.no_grad():
        return m(x, K.double(), c2w.double(), valid)


def test_moving_every_camera_by_one_rigid_transform_changes_nothing():
    m = full_strength_fusion()
    x = tokens(2, 3)
    K, c2w = cameras(2, 3)
    out = fuse(m, x, K, c2w)
    for seed in range(3):
        G = rigid(1000 + seed)
        moved = fuse(m, x, K, G.float() @ c2w)
        torch.testing.assert_close(moved, out, rtol=1e-6, atol=1e-7)


def test_the_invariance_is_not_vacuous():
    """Moving one camera alone, or scaling the scene, does change the output."""
    m = full_strength_fusion()
    x = tokens(1, 2)
    K, c2w = cameras(1, 2)
    out = fuse(m, x, K, c2w)
    one = c2w.clone()
    one[0, 1] = rigid(7).float() @ one[0, 1]
    assert (fuse(m, x, K, one) - out).abs().max() > 1e-3
    scaled = c2w.clone()
    scaled[..., :3, 3] *= 3.0
    assert (fuse(m, x, K, scaled) - out).abs().max() > 1e-3


def test_permuting_cameras_with_their_tokens_permutes_the_output():
    m = full_strength_fusion()
    x = tokens(2, 3)
    K, c2w = cameras(2, 3)
    valid = torch.tensor([[True, True, True], [True, False, True]])
    out = fuse(m, x, K, c2w, valid)
    perm = torch.tensor([2, 0, 1])
    permuted = fuse(m, x[:, perm], K[:, perm], c2w[:, perm], valid[:, perm])
    torch.testing.assert_close(permuted, out[:, perm], rtol=1e-6, atol=1e-7)


def test_a_padded_view_does_not_change_the_valid_outputs():
    m = full_strength_fusion()
    x = tokens(1, 2)
    K, c2w = cameras(1, 2)
    alone = fuse(m, x, K, c2w)
    # The same two views plus a padded slot holding garbage: zero intrinsics (as an unwritten cache
    # row has), a non-rigid pose and huge tokens.
    x3 = torch.cat([x[:, :1], 1e3 * tokens(1, 1, seed=9), x[:, 1:]], dim=1)
    K3 = torch.cat([K[:, :1], torch.zeros(1, 1, 3, 3), K[:, 1:]], dim=1)
    c2w3 = torch.cat([c2w[:, :1], 5 * torch.rand(1, 1, 4, 4), c2w[:, 1:]], dim=1)
    valid = torch.tensor([[True, False, True]])
    out = fuse(m, x3, K3, c2w3, valid)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[:, [0, 2]], alone, rtol=1e-6, atol=1e-7)
    assert (out[:, 1] == 0).all()


def test_with_one_camera_the_projective_part_cancels():
    """Attention over a single view's tokens does not depend on that view's camera."""
    torch.manual_seed(0)
    attn = Attention(DIM, HEADS).double()
    x = tokens(1, 1)[:, 0]
    outs = []
    for seed in range(3):
        K, c2w = cameras(1, 1, seed=seed)
        pos = PRoPE(K.double(), c2w.double(), None, grid=GRID, head_dim=DIM // HEADS, image_size=SIZE)
        with torch.no_grad():
            outs.append(attn(x, pos=pos))
    torch.testing.assert_close(outs[1], outs[0])
    torch.testing.assert_close(outs[2], outs[0])


def test_no_prope_ablation_ignores_the_cameras():
    m = full_strength_fusion(GeometryConfig(heads=HEADS, mlp_ratio=2.0, prope=False, ray_embedding=False))
    x = tokens(1, 2)
    K, c2w = cameras(1, 2)
    out = fuse(m, x, K, c2w)
    other = c2w.clone()
    other[0, 1] = rigid(11).float() @ other[0, 1]
    torch.testing.assert_close(fuse(m, x, K, other), out)


def test_head_width_must_split_into_projective_and_rotary_parts():
    K, c2w = cameras(1, 1)
    with pytest.raises(ValueError, match="divisible by 8"):
        PRoPE(K, c2w, None, grid=GRID, head_dim=12, image_size=SIZE)


def test_output_transform_undoes_the_value_transform_token_by_token():
    """A token attending only to itself gets its own value back: P_i P_i^-1 = I, and the output's
    rotation is the inverse of the value's."""
    K, c2w = cameras(2, 3)
    pos = PRoPE(K, c2w, None, grid=GRID, head_dim=16, image_size=SIZE)
    v = torch.randn(2, HEADS, 3 * GRID * GRID, 16)
    torch.testing.assert_close(pos.on_o(pos.on_v(v)), v, rtol=1e-4, atol=1e-5)
    assert (pos.on_v(v) - v).abs().max() > 1e-2  # the transform itself is not the identity


def test_normalised_intrinsics_by_hand():
    """[[fx/W, 0, cx/W - 0.5], [0, fy/H, cy/H - 0.5], [0, 0, 1]] (PRoPE's reference code,
    prope/per_img_camera.py): a centred camera gets a zero principal point, an off-centre one its
    offset from the centre in image widths."""
    from trainer.prope import normalise_intrinsics

    centred = torch.tensor([[50.0, 0, 32], [0, 60, 24], [0, 0, 1]], dtype=torch.float64)
    expected = torch.tensor([[50 / 64, 0, 0], [0, 60 / 48, 0], [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(normalise_intrinsics(centred, width=64, height=48), expected, rtol=0, atol=1e-15)
    off = torch.tensor([[50.0, 0, 16], [0, 60, 36], [0, 0, 1]], dtype=torch.float64)
    expected = torch.tensor([[50 / 64, 0, -0.25], [0, 60 / 48, 0.25], [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(normalise_intrinsics(off, width=64, height=48), expected, rtol=0, atol=1e-15)


def test_projection_matrix_by_hand_and_against_the_camera_contract():
    """P = lift(K_norm) . w2c maps a world point to image coordinates normalised to [-0.5, 0.5]:
    u / W - 0.5 and v / H - 0.5 of the pixel position that cache_schemas.camera.project gives."""
    import numpy as np

    from cache_schemas.camera import project
    from trainer.prope import projection_matrices

    W, H = 64, 48
    K = torch.tensor([[50.0, 0, 16], [0, 60, 36], [0, 0, 1]], dtype=torch.float64)
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, 3] = torch.tensor([1.0, 2.0, 3.0])  # camera at (1, 2, 3), axes aligned with the world's
    P, P_inv = projection_matrices(K, c2w, W, H)
    # w2c = [I, -t]; lift(K_norm) . w2c row by row.
    fx, fy, cx, cy = 50 / 64, 60 / 48, -0.25, 0.25
    by_hand = torch.tensor(
        [[fx, 0, cx, -(fx * 1 + cx * 3)], [0, fy, cy, -(fy * 2 + cy * 3)], [0, 0, 1, -3], [0, 0, 0, 1]], dtype=torch.float64
    )
    torch.testing.assert_close(P, by_hand, rtol=0, atol=1e-14)
    torch.testing.assert_close(P_inv @ P, torch.eye(4, dtype=torch.float64), rtol=0, atol=1e-12)

    # A general camera: rotated, off-centre, non-square image.
    K2 = torch.tensor([[70.0, 0, 40.5], [0, 65, 19.25], [0, 0, 1]], dtype=torch.float64)
    c2w2 = rigid(3)
    P2, _ = projection_matrices(K2, c2w2, W, H)
    points = torch.tensor([[0.3, -0.2, 0.5], [1.0, 1.0, -1.0], [-2.0, 0.5, 0.1]], dtype=torch.float64)
    uv, z = project(K2.numpy(), c2w2.numpy(), points.numpy())
    homog = (P2 @ torch.cat([points, torch.ones(3, 1, dtype=torch.float64)], 1).T).T
    normalised = (homog[:, :2] / homog[:, 2:3]).numpy()
    np.testing.assert_allclose(normalised, uv / [W, H] - 0.5, rtol=0, atol=1e-12)
    np.testing.assert_allclose(homog[:, 2].numpy(), z, rtol=1e-12)

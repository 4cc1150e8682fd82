"""The random-shift augmentation keeps the camera contract: after a shift, a known 3D point
projects through the shifted K onto the pixel its image content moved to, and the shifted ray
targets are the rays of the shifted K."""

from __future__ import annotations

import numpy as np
import torch

from cache_schemas.camera import project, ray_map
from cache_schemas.format import CONF_LOGIT, RAY
from trainer.augment import random_shift

H = W = 224
K0 = np.array([[200.0, 0.0, 112.0], [0.0, 190.0, 108.0], [0.0, 0.0, 1.0]])
C2W = np.eye(4)
POINT = np.array([[0.13, -0.07, 1.3]])  # in front of the camera (OpenCV: z forward, y down)


def _batch(views: int = 2, samples: int = 3) -> dict[str, torch.Tensor]:
    ((u, v),) = project(K0, C2W, POINT)[0]
    rgb = torch.zeros(samples, views, 3, H, W, dtype=torch.uint8)
    rgb[..., int(v), int(u)] = 255  # the point's pixel, lit
    rays = torch.from_numpy(ray_map(K0, H, W))
    targets = torch.zeros(samples, views, 4, H, W, dtype=torch.float16)
    targets[:, :, RAY] = rays.half()
    targets[:, :, CONF_LOGIT] = 10.0
    K = torch.from_numpy(K0).float().repeat(samples, views, 1, 1)
    return {"rgb": rgb, "K": K, "c2w": torch.from_numpy(C2W).float().repeat(samples, views, 1, 1), "targets": targets}


def test_a_shifted_image_and_its_k_agree_on_a_known_point() -> None:
    batch = _batch()
    out = random_shift(batch, max_shift=12, generator=torch.Generator().manual_seed(3))
    moved = 0
    for b in range(3):
        for k in range(2):
            K = out["K"][b, k].double().numpy()
            ((u, v),) = project(K, C2W, POINT)[0]
            lit = np.argwhere(out["rgb"][b, k, 0].numpy() == 255)
            assert lit.tolist() == [[int(v), int(u)]]  # the content sits where the new K projects the point
            moved += (K[0, 2], K[1, 2]) != (K0[0, 2], K0[1, 2])
            np.testing.assert_array_equal(K[[0, 1], [0, 1]], K0[[0, 1], [0, 1]])  # focal lengths untouched
    assert moved >= 4  # the shifts are not all zero


def test_shifted_ray_targets_are_the_rays_of_the_shifted_k() -> None:
    out = random_shift(_batch(), max_shift=12, generator=torch.Generator().manual_seed(5))
    for b in range(3):
        for k in range(2):
            K = out["K"][b, k].double().numpy()
            target = out["targets"][b, k].float()
            covered = torch.isfinite(target[CONF_LOGIT])
            dx, dy = int(K[0, 2] - K0[0, 2]), int(K[1, 2] - K0[1, 2])
            assert int((~covered).sum()) == H * W - (H - abs(dy)) * (W - abs(dx))  # exactly the uncovered band is gated out
            expected = torch.from_numpy(ray_map(K, H, W))
            err = (target[RAY] - expected).abs()[:, covered]
            assert float(err.max()) < 2e-3  # float16 targets


def test_no_shift_leaves_the_batch_alone() -> None:
    batch = _batch()
    assert random_shift(batch, max_shift=0) is batch


def test_coarse_targets_shift_in_whole_coarse_pixels() -> None:
    """Targets pooled to 56 (factor 4) shift by offsets that are multiples of 4 image pixels, and
    stay the rays of the shifted camera at the coarse pixel centres (K / 4)."""
    from trainer.losses import pooled_targets

    batch = _batch()
    batch["targets"] = pooled_targets(batch["targets"], 56)
    out = random_shift(batch, max_shift=8, generator=torch.Generator().manual_seed(11))
    shifts = out["K"][..., :2, 2] - batch["K"][..., :2, 2]
    assert bool((shifts % 4 == 0).all()) and bool((shifts != 0).any())
    for b in range(3):
        for k in range(2):
            coarse = np.diag([0.25, 0.25, 1.0]) @ out["K"][b, k].double().numpy()
            target = out["targets"][b, k]
            covered = torch.isfinite(target[CONF_LOGIT])
            err = (target[RAY] - torch.from_numpy(ray_map(coarse, 56, 56))).abs()[:, covered]
            assert float(err.max()) < 2e-3
            ((u, v),) = project(out["K"][b, k].double().numpy(), C2W, POINT)[0]
            assert np.argwhere(out["rgb"][b, k, 0].numpy() == 255).tolist() == [[int(v), int(u)]]

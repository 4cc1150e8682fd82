"""The gated distillation loss (paper eqs 5-6) against an independent computation, the gate's
direction, padded views, and the all-gated batch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trainer.losses import action_loss, flow_matching_errors, gated_distillation_loss

TAU = 0.1
LOGIT_TAU = math.log(TAU / (1 - TAU))  # sigmoid(c) > tau  <=>  c > logit(tau)


def reference_loss(pred: np.ndarray, target: np.ndarray, valid: np.ndarray, tau: float = TAU, eps: float = 1e-6) -> float:
    """Eqs 5-6 written out pixel by pixel in float64."""
    num, den = 0.0, 0.0
    b, v, _, h, w = pred.shape
    for bi in range(b):
        for vi in range(v):
            if not valid[bi, vi]:
                continue
            for i in range(h):
                for j in range(w):
                    conf = 1.0 / (1.0 + math.exp(-float(target[bi, vi, 3, i, j])))
                    if conf <= tau:
                        continue
                    dq = pred[bi, vi, :2, i, j].astype(np.float64) - target[bi, vi, :2, i, j]
                    dd = float(pred[bi, vi, 2, i, j]) - float(target[bi, vi, 2, i, j])
                    num += 0.5 * float(dq @ dq) + dd * dd
                    den += 1.0
    return num / (den + eps)


def _example(seed: int = 0, b: int = 2, v: int = 3, h: int = 5, w: int = 6):
    g = torch.Generator().manual_seed(seed)
    pred = torch.randn(b, v, 3, h, w, generator=g)
    target = torch.randn(b, v, 4, h, w, generator=g)
    target[:, :, 3] = LOGIT_TAU + 2.0 * torch.randn(b, v, h, w, generator=g)  # about half the pixels gated out
    valid = torch.tensor([[True, False, True], [True, True, False]])[:b, :v]
    return pred, target, valid


def test_matches_an_independent_computation_of_eqs_5_and_6():
    pred, target, valid = _example()
    got = gated_distillation_loss(pred, target, valid, tau=TAU)
    want = reference_loss(pred.numpy(), target.numpy(), valid.numpy())
    assert got.ndim == 0
    assert got.item() == pytest.approx(want, rel=1e-5)


def test_float16_targets_as_stored_in_the_cache():
    pred, target, valid = _example(seed=1)
    target = target.half()
    want = reference_loss(pred.numpy(), target.float().numpy(), valid.numpy())
    assert gated_distillation_loss(pred, target, valid).item() == pytest.approx(want, rel=1e-5)


def test_gate_passes_confident_pixels_and_drops_the_rest():
    pred = torch.zeros(1, 1, 3, 1, 2)
    target = torch.zeros(1, 1, 4, 1, 2)
    target[0, 0, 2] = torch.tensor([1.0, 3.0])  # log-z errors 1 and 3
    target[0, 0, 3] = torch.tensor([LOGIT_TAU + 0.05, LOGIT_TAU - 0.05])  # pixel 0 above tau, pixel 1 below
    loss = gated_distillation_loss(pred, target, torch.ones(1, 1, dtype=torch.bool), tau=TAU)
    assert loss.item() == pytest.approx(1.0, rel=1e-5)  # only pixel 0: (0 - 1)^2 / 1
    # The threshold is the argument: with tau above both confidences nothing passes.
    assert gated_distillation_loss(pred, target, torch.ones(1, 1, dtype=torch.bool), tau=0.2).item() == 0.0


def test_ray_term_is_half_the_squared_distance():
    pred = torch.zeros(1, 1, 3, 1, 1)
    target = torch.zeros(1, 1, 4, 1, 1)
    target[0, 0, :2, 0, 0] = torch.tensor([3.0, 4.0])
    target[0, 0, 3] = 10.0
    assert gated_distillation_loss(pred, target, torch.ones(1, 1, dtype=torch.bool)).item() == pytest.approx(12.5, rel=1e-5)


def test_a_padded_view_contributes_nothing():
    pred, target, valid = _example(seed=2)
    base = gated_distillation_loss(pred, target, valid)
    pred2, target2 = pred.clone(), target.clone()
    pred2[0, 1] = 1e6  # view 1 of sample 0 is padded
    target2[0, 1, :3] = float("nan")
    target2[0, 1, 3] = 50.0  # would pass the gate were the view valid
    changed = gated_distillation_loss(pred2, target2, valid)
    assert torch.isfinite(changed) and changed.item() == base.item()


def test_all_gated_batch_gives_a_finite_zero_with_finite_gradients():
    pred = torch.randn(2, 2, 3, 4, 4, requires_grad=True)
    target = torch.randn(2, 2, 4, 4, 4)
    target[:, :, 3] = -20.0
    target[0, 0, :3] = float("inf")  # gated-out pixels may hold anything
    loss = gated_distillation_loss(pred, target, torch.ones(2, 2, dtype=torch.bool))
    assert torch.isfinite(loss) and loss.item() == 0.0
    loss.backward()
    assert torch.isfinite(pred.grad).all() and (pred.grad == 0).all()
    none_valid = gated_distillation_loss(pred, torch.zeros(2, 2, 4, 4, 4), torch.zeros(2, 2, dtype=torch.bool))
    assert none_valid.item() == 0.0


def test_shape_errors_are_clear():
    with pytest.raises(ValueError, match="expected"):
        gated_distillation_loss(torch.zeros(1, 1, 4, 2, 2), torch.zeros(1, 1, 4, 2, 2), torch.ones(1, 1, dtype=torch.bool))


def test_flow_matching_loss_leaves_out_padded_chunk_steps():
    velocity = torch.zeros(1, 3, 2)
    noise = torch.zeros(1, 3, 2)
    actions = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [100.0, 100.0]]])
    is_pad = torch.tensor([[False, False, True]])
    assert action_loss(flow_matching_errors(velocity, noise, actions), is_pad).item() == pytest.approx((1 + 4) / 2)


def test_pooled_ray_targets_are_the_rays_of_the_pooled_camera() -> None:
    """Pooling by f is the camera K / f (rule 4 at the coarse pixel centres); a block with one
    gated-out or non-finite pixel is gated out."""
    import numpy as np

    from cache_schemas.camera import ray_map
    from trainer.losses import pooled_targets

    K = np.array([[200.0, 0.0, 110.0], [0.0, 190.0, 115.0], [0.0, 0.0, 1.0]])
    target = torch.zeros(1, 1, 4, 224, 224)
    target[0, 0, :2] = torch.from_numpy(ray_map(K, 224, 224))
    target[0, 0, 2] = 0.3
    target[0, 0, 3] = 5.0
    target[0, 0, 3, 9, 13] = -5.0  # one fine pixel fails the gate: its block (2, 3) at factor 4
    target[0, 0, 2, 100, 200] = float("nan")  # block (25, 50)
    pooled = pooled_targets(target, 56)
    coarse = np.diag([0.25, 0.25, 1.0]) @ K
    np.testing.assert_allclose(pooled[0, 0, :2].numpy(), ray_map(coarse, 56, 56), atol=1e-5)
    gated = pooled[0, 0, 3] > 0
    assert not gated[2, 3] and not gated[25, 50] and int((~gated).sum()) == 2
    assert pooled_targets(target, 224) is target

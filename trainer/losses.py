"""Losses: the gated distillation loss (paper eqs 5-6) and the flow-matching action loss.

    m = valid view  and  sigmoid(c) > tau                                     (eq. 5, the gate)
    L_distill = sum m (0.5 ||q_hat - q||^2 + (d_hat - d)^2) / (sum m + eps)   (eq. 6)

The sums run over every view and pixel of the batch: a masked mean over all supervised pixels, so
for one sample it is exactly eq. 6 and a batch weighs every supervised pixel equally. Gated-out
pixels are selected away (not multiplied by zero), so non-finite targets there cannot leak into the
loss or its gradient.
"""

from __future__ import annotations

import torch
from torch import Tensor

from cache_schemas.format import CHANNELS, CONF_LOGIT, LOG_Z, RAY
from cache_schemas.gate import gate_threshold


def gated_distillation_loss(pred: Tensor, target: Tensor, valid: Tensor, tau: float = 0.1, eps: float = 1e-6) -> Tensor:
    """pred (B, V, 3, H, W): ray_x, ray_y, log_z; target (B, V, 4, H, W) in the cache's channel order
    (ray_x, ray_y, log_z, conf_logit); valid (B, V) bool. Returns a scalar tensor."""
    if pred.shape[2] != 3 or target.shape[2] != len(CHANNELS) or pred.shape[:2] != target.shape[:2] or pred.shape[3:] != target.shape[3:]:
        raise ValueError(f"pred {tuple(pred.shape)} / target {tuple(target.shape)}: expected (B, V, 3, H, W) and (B, V, 4, H, W)")
    if valid.shape != pred.shape[:2]:
        raise ValueError(f"valid {tuple(valid.shape)} does not match (B, V) = {tuple(pred.shape[:2])}")
    pred = pred.float()
    target = target.to(pred.device, torch.float32)
    # The cache's gate (sigmoid(c) > tau, compared as logits: cache_schemas/gate.py).
    gate = (target[:, :, CONF_LOGIT] > gate_threshold(tau)) & valid.to(pred.device, torch.bool)[:, :, None, None]  # (B, V, H, W)
    # pred's channels are the cache's first three (ray_x, ray_y, log_z), in the same order.
    # Select before squaring: the gradient of a squared non-finite target would be NaN even where
    # the selection drops it.
    err = torch.where(gate[:, :, None], pred - target[:, :, : LOG_Z + 1], torch.zeros((), device=pred.device))
    per_pixel = 0.5 * err[:, :, RAY].square().sum(dim=2) + err[:, :, LOG_Z].square()
    return per_pixel.sum() / (gate.sum() + eps)


def pooled_targets(target: Tensor, size: int) -> Tensor:
    """(B, V, 4, H, W) targets at (size, size), each coarse pixel the block of fine pixels it covers:
    ray and log z averaged (the ray map is affine in the pixel, so the block's mean ray is the ray
    at the coarse pixel's centre, rule 4 at K / factor), the confidence logit its block's minimum,
    so a coarse pixel is supervised only where all its fine pixels pass the gate. Non-finite
    values stay inside gated-out blocks (a non-finite pixel's logit fails the gate)."""
    h = target.shape[-1]
    if size == h:
        return target
    if h % size:
        raise ValueError(f"targets of side {h} cannot be pooled to {size}")
    b, v = target.shape[:2]
    x = target.float().flatten(0, 1)
    values = torch.nn.functional.avg_pool2d(x[:, : LOG_Z + 1], h // size)
    conf = -torch.nn.functional.max_pool2d(-x[:, CONF_LOGIT : CONF_LOGIT + 1], h // size)
    conf = torch.where(torch.isfinite(values).all(dim=1, keepdim=True), conf, torch.full_like(conf, float("-inf")))
    return torch.cat([values, conf], dim=1).reshape(b, v, len(CHANNELS), size, size)


def flow_matching_loss(velocity: Tensor, noise: Tensor, actions: Tensor, is_pad: Tensor | None = None) -> Tensor:
    """pi0's objective: the network predicts u = noise - actions at x_t = t noise + (1 - t) actions.
    Mean squared error over chunk steps and action dimensions, padded steps excluded."""
    err = (velocity.float() - (noise - actions).float()).square().mean(dim=-1)  # (B, T)
    if is_pad is None:
        return err.mean()
    keep = (~is_pad).float()
    return (err * keep).sum() / keep.sum().clamp_min(1.0)

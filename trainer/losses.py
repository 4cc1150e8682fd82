"""Losses: the gated distillation loss (paper eqs 5-6) and the flow-matching action loss.

    m = valid view  and  sigmoid(c) > tau                                     (eq. 5, the gate)
    L_distill = sum m (0.5 ||q_hat - q||^2 + (d_hat - d)^2) / (sum m + eps)   (eq. 6)

The sums run over every view and pixel of the batch: a masked mean over all supervised pixels, so
for one sample it is exactly eq. 6 and a batch weighs every supervised pixel equally. Gated-out
pixels are selected away (not multiplied by zero), so non-finite targets there cannot leak into the
loss or its gradient.

Each loss is also kept as a sum and a count (`gated_distillation_sum` over `distillation_gate`,
`flow_matching_errors` over `kept_steps`): training on several ranks or micro-batches pools the
sums over the pooled counts, so its loss is the global batch's, not a mean of per-rank means.
"""

from __future__ import annotations

import torch
from torch import Tensor

from cache_schemas.format import CHANNELS, CONF_LOGIT, LOG_Z, RAY
from cache_schemas.gate import gate_threshold

DISTILL_EPS = 1e-6  # eq. 6's eps, added once to the (global) count of supervised pixels


def distillation_gate(target: Tensor, valid: Tensor, tau: float = 0.1) -> Tensor:
    """(B, V, H, W) bool: the pixels eq. 6 supervises, the cache's gate (sigmoid(c) > tau, compared
    as logits: cache_schemas/gate.py) on valid views. A function of the batch alone, so the
    trainer can pool the counts of a global batch before any forward pass."""
    if target.shape[2] != len(CHANNELS) or valid.shape != target.shape[:2]:
        raise ValueError(f"target {tuple(target.shape)} / valid {tuple(valid.shape)}: expected (B, V, 4, H, W) and (B, V)")
    return (target[:, :, CONF_LOGIT].float() > gate_threshold(tau)) & valid.to(target.device, torch.bool)[:, :, None, None]


def gated_distillation_sum(pred: Tensor, target: Tensor, gate: Tensor) -> Tensor:
    """The numerator of eq. 6: pred (B, V, 3, H, W) ray_x, ray_y, log_z; target (B, V, 4, H, W) in the
    cache's channel order (ray_x, ray_y, log_z, conf_logit); gate (B, V, H, W) from distillation_gate."""
    if pred.shape[2] != 3 or target.shape[2] != len(CHANNELS) or pred.shape[:2] != target.shape[:2] or pred.shape[3:] != target.shape[3:]:
        raise ValueError(f"pred {tuple(pred.shape)} / target {tuple(target.shape)}: expected (B, V, 3, H, W) and (B, V, 4, H, W)")
    pred = pred.float()
    target = target.to(pred.device, torch.float32)
    # pred's channels are the cache's first three (ray_x, ray_y, log_z), in the same order.
    # Select before squaring: the gradient of a squared non-finite target would be NaN even where
    # the selection drops it.
    err = torch.where(gate.to(pred.device)[:, :, None], pred - target[:, :, : LOG_Z + 1], torch.zeros((), device=pred.device))
    per_pixel = 0.5 * err[:, :, RAY].square().sum(dim=2) + err[:, :, LOG_Z].square()
    return per_pixel.sum()


def gated_distillation_loss(pred: Tensor, target: Tensor, valid: Tensor, tau: float = 0.1, eps: float = DISTILL_EPS) -> Tensor:
    """Eq. 6 over one batch: a scalar tensor."""
    if valid.shape != pred.shape[:2]:
        raise ValueError(f"valid {tuple(valid.shape)} does not match (B, V) = {tuple(pred.shape[:2])}")
    gate = distillation_gate(target.to(pred.device), valid, tau)
    return gated_distillation_sum(pred, target, gate) / (gate.sum() + eps)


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


def flow_matching_errors(velocity: Tensor, noise: Tensor, actions: Tensor) -> Tensor:
    """pi0's objective: the network predicts u = noise - actions at x_t = t noise + (1 - t) actions.
    (B, T): the squared error of each chunk step, averaged over action dimensions."""
    return (velocity.float() - (noise - actions).float()).square().mean(dim=-1)


def kept_steps(is_pad: Tensor) -> Tensor:
    """(B, T) float: 1 on chunk steps inside the episode, 0 on padding past its end."""
    return (~is_pad.bool()).float()


def action_loss(errors: Tensor, is_pad: Tensor | None = None) -> Tensor:
    """The action loss of one batch: the mean of flow_matching_errors (B, T) over kept chunk steps."""
    if is_pad is None:
        return errors.mean()
    keep = kept_steps(is_pad).to(errors.device)
    return (errors * keep).sum() / keep.sum().clamp_min(1.0)

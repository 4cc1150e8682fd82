"""The two-stage curriculum (docs/design.md, "Trainer"; paper appendix D).

Stage 1 trains only the geometric parameters (ray embedding, fusion with PRoPE, point head) under
lambda_act 0.1, lambda_distill 1.0; everything else is frozen (requires_grad False, and not given
to the optimiser, so it stays bit-identical). Stage 2 starts from stage 1's checkpoint and trains
all parameters under 1.0 and 0.05. The numbers live in the recipe (recipes/paper.json).
"""

from __future__ import annotations

import torch

from trainer.policies.base import G3Policy
from trainer.recipe import Recipe, Stage


def set_trainable(policy: G3Policy, stage: Stage) -> list[tuple[str, torch.nn.Parameter]]:
    """Freeze per the stage; returns the (name, parameter) pairs that train. The point head trains
    only where the stage has a distillation loss: without one nothing reaches it (and DDP refuses
    parameters that get no gradient)."""
    trainable = []
    for name, p in policy.named_parameters():
        head_unused = name.startswith("point_head.") and stage.lambda_distill == 0
        p.requires_grad_((stage.train == "all" or policy.is_geometry(name)) and not head_unused)
        if p.requires_grad:
            trainable.append((name, p))
    return trainable


def make_optimizer(params: list[tuple[str, torch.nn.Parameter]], recipe: Recipe) -> torch.optim.AdamW:
    return torch.optim.AdamW(
        [p for _, p in params], lr=recipe.peak_lr, betas=tuple(recipe.betas), eps=recipe.eps, weight_decay=recipe.weight_decay
    )

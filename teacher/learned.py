"""What the learned teachers (pi3x, da3, moge2) share when they run: the dtype their networks
compute in on each device, the logit that marks a view they did not run, and the info a cache
records of them."""

from __future__ import annotations

from typing import Any

import torch

from teacher.base import TeacherInfo

# Invalid views are not run; their slots get a logit far below any gate so they supervise nothing
# even for a reader that ignores `valid`.
INVALID_CONF_LOGIT = -30.0


def compute_dtype(device: torch.device | str, dtype: torch.dtype | None) -> torch.dtype:
    """The autocast dtype of a network's transformer: bf16 on CUDA, fp32 elsewhere, unless asked.
    Weights stay fp32, and each teacher runs its heads in fp32."""
    return dtype or (torch.bfloat16 if torch.device(device).type == "cuda" else torch.float32)


def check_batch_size(batch_size: int) -> int:
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    return batch_size


def learned_info(
    name: str,
    version: str,
    checkpoint_sha256: str | None,
    config: dict[str, Any],
    dtype: torch.dtype,
    licence: str | None,
    repo_id: str | None,
) -> TeacherInfo:
    """The info of a learned teacher: random weights when there is no checkpoint, and then no
    licence (there are no weights to license)."""
    return TeacherInfo(
        name=name,
        version=version,
        checkpoint_sha256=checkpoint_sha256,
        config={**config, "compute_dtype": str(dtype).removeprefix("torch.")},
        random_init=checkpoint_sha256 is None,
        licence=None if checkpoint_sha256 is None else licence,
        repo_id=repo_id,
    )

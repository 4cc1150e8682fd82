"""The device a policy runs on and the precision it computes in, shared by training and inference
so that a served policy computes as it was trained."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

import torch

from cache_schemas.errors import G3VLAError


def resolve_device(name: str) -> torch.device:
    """`auto` is CUDA when there is one, else the CPU; an explicit CUDA device must exist."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise G3VLAError("--device cuda asked for, but no CUDA device is available")
    return device


def autocast(device: torch.device, precision: str) -> AbstractContextManager:
    """bf16 autocast on a CUDA device that supports it; float32 elsewhere (the CPU)."""
    if precision == "bf16" and device.type == "cuda" and torch.cuda.is_bf16_supported():
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return nullcontext()

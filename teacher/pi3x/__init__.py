"""Our implementation of the pi3X geometry teacher (yyfz/Pi3, class Pi3X), loading the released
yyfz233/Pi3X `model.safetensors` directly. Each file says which upstream file it follows.

Names are imported on first use, so that naming the teacher (its plugin, for the command line)
does not import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "CheckpointError": "checkpoint",
    "LoadReport": "checkpoint",
    "inspect_checkpoint": "checkpoint",
    "load_checkpoint": "checkpoint",
    "Pi3XConfig": "config",
    "Pi3XNet": "model",
    "local_points": "outputs",
    "Pi3XTeacher": "teacher",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)

"""The one interface every teacher implements (DESIGN.md, Teachers).

A teacher sees frames exactly as they are stored in the cache (the stored-image rule), so its
targets are in the stored image's virtual camera, and knows nothing of executors or caches.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

# Channel order of `targets` in the cache; teachers return exactly this order.
CHANNELS = ("ray_x", "ray_y", "log_z", "conf_logit")


@dataclass(frozen=True)
class TeacherBatch:
    """B stored-convention frames of one camera slot or of several, flattened to a batch."""

    rgb: np.ndarray  # (B, H, W, 3) uint8
    K: np.ndarray  # (B, 3, 3) float64, intrinsics of the stored image
    depth: np.ndarray | None  # (B, H, W) float32 planar depth in metres, or None
    valid: np.ndarray  # (B,) bool: the view exists


@dataclass(frozen=True)
class TeacherInfo:
    """What goes into the cache attributes under `teacher`."""

    name: str
    version: str
    checkpoint_sha256: str | None
    config: dict[str, Any]
    random_init: bool = False
    # What log_z is the log of: metric planar depth, or a teacher's own (non-metric) local depth.
    depth_kind: str = "teacher_log_depth"

    def as_attrs(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "version": self.version,
            "checkpoint_sha256": self.checkpoint_sha256,
            "config": self.config,
            "random_init": self.random_init,
            "depth_kind": self.depth_kind,
        }


class Teacher(Protocol):
    info: TeacherInfo
    needs_depth: bool  # the pipeline decodes depth only for teachers that use it
    uses_torch: bool  # a torch teacher gets torch's thread pool; others leave it to the decoder

    def predict(self, batch: TeacherBatch) -> np.ndarray:
        """float32 targets (B, 4, H, W) in CHANNELS order. Invalid views may hold anything."""
        ...

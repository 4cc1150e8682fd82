"""The teacher's batch size for its device: given, a default on the CPU, or probed on an accelerator.

Probing runs the teacher's own predict on dummy frames of the build's shape, doubling the batch
until the device runs out of memory or PROBE_MAX is reached, and keeps the largest that ran. A
batch that still runs out of memory during the build (fragmentation, another process on the
device) is split in halves and the smaller size kept: an out-of-memory error never ends a build.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from cache_schemas.errors import TeacherError
from cache_schemas.format import RESOLUTION
from pipeline.build import BuildConfig
from teacher.base import Teacher, TeacherBatch

CPU_DEFAULT = 16  # view-frames; on the CPU a bigger batch buys nothing and delays the first write
PROBE_MAX = 512  # view-frames; beyond this the host side, not the batch, limits throughput


@dataclass
class TeacherBatching:
    teacher: Teacher
    size: int  # view-frames per teacher call
    reason: str
    probed: bool = False  # a probed size is printed; a given one or the CPU's default is not

    @property
    def announcement(self) -> str:
        return f"teacher batch size: {self.size} view-frames ({self.reason})"

    def predict(self, batch: TeacherBatch) -> np.ndarray:
        """The targets of `batch`, halving the batch size for good if the device runs out of memory."""
        try:
            return self.teacher.predict(batch)
        except Exception as exc:
            rows = int(batch.valid.shape[0])
            if not _is_out_of_memory(exc) or rows == 1:
                raise
            _free_device_memory()
            views = int(batch.valid.shape[1])
            self.size = max(views, self.size // 2)
            print(
                f"teacher ran out of device memory at {rows * views} view-frames; batch size now {self.size}", file=sys.stderr, flush=True
            )
            half = rows // 2
            return np.concatenate([self.predict(batch.rows(0, half)), self.predict(batch.rows(half, rows))])


def choose_batch_size(config: BuildConfig, given: int | None) -> TeacherBatching:
    """The teacher of `config`, built for the batch size it runs at on its device."""
    if given is not None:
        return TeacherBatching(config.with_teacher_batch_size(given).make_teacher(), given, "given")
    device = config.teacher.target.device
    if not device.startswith("cuda"):
        return TeacherBatching(config.with_teacher_batch_size(CPU_DEFAULT).make_teacher(), CPU_DEFAULT, f"default on {device}")
    # The teacher's own chunking is set above any probe, so the batch the pipeline hands it is the one that runs.
    teacher = config.with_teacher_batch_size(PROBE_MAX).make_teacher()
    size = probe_batch_size(teacher, len(config.profile.cameras), config.teacher.plugin.needs_depth)
    return TeacherBatching(teacher, size, f"the largest that fits {device}, probed up to {PROBE_MAX}", probed=True)


def probe_batch_size(teacher: Teacher, views: int, needs_depth: bool, limit: int = PROBE_MAX) -> int:
    """The largest power-of-two multiple of `views` view-frames (up to `limit`) the teacher runs."""
    best, rows = 0, 1
    while rows * views <= limit:
        try:
            teacher.predict(dummy_frames(rows, views, needs_depth))
        except Exception as exc:
            if not _is_out_of_memory(exc):
                raise
            _free_device_memory()
            break
        best, rows = rows, rows * 2
    _free_device_memory()
    if best == 0:
        raise TeacherError(f"the teacher does not fit its device even with one frame of {views} views")
    return best * views


def dummy_frames(rows: int, views: int, needs_depth: bool, size: int = RESOLUTION) -> TeacherBatch:
    K = np.array([[size, 0.0, size / 2], [0.0, size, size / 2], [0.0, 0.0, 1.0]])
    return TeacherBatch(
        rgb=np.full((rows, views, size, size, 3), 127, np.uint8),
        K=np.broadcast_to(K, (rows, views, 3, 3)).copy(),
        depth=np.ones((rows, views, size, size), np.float32) if needs_depth else None,
        valid=np.ones((rows, views), bool),
        c2w=np.broadcast_to(np.eye(4), (rows, views, 4, 4)).copy(),
    )


def _is_out_of_memory(exc: BaseException) -> bool:
    import torch

    return isinstance(exc, torch.OutOfMemoryError) or "out of memory" in str(exc).lower()


def _free_device_memory() -> None:
    import torch

    if torch.cuda.is_available():
        torch.cuda.empty_cache()

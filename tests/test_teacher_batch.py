"""The teacher's batch size for its device: probing keeps the largest batch that runs, and a batch
that still runs out of memory during the build is split, never a crash. No GPU runs here, so the
device is a teacher that raises torch's out-of-memory error above a fixed number of view-frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cache_schemas.errors import TeacherError
from pipeline.teacher_batch import TeacherBatching, dummy_frames, probe_batch_size
from teacher.base import TeacherBatch


class _DeviceOfLimitedMemory:
    """Runs batches of at most `limit` view-frames; returns each frame's mean value as its targets."""

    def __init__(self, limit: int):
        self.limit = limit
        self.calls: list[int] = []

    def predict(self, batch: TeacherBatch) -> np.ndarray:
        b, v = batch.valid.shape
        self.calls.append(b * v)
        if b * v > self.limit:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return np.broadcast_to(batch.rgb.mean(axis=(2, 3, 4), dtype=np.float32)[:, :, None, None, None], (b, v, 4, 8, 8)).copy()


@pytest.mark.parametrize(("limit", "expected"), [(24, 16), (2, 2), (1000, 512)])
def test_probe_keeps_the_largest_batch_that_runs(limit, expected):
    assert probe_batch_size(_DeviceOfLimitedMemory(limit), views=2, needs_depth=False) == expected


def test_a_teacher_that_fits_no_frame_is_a_clear_error():
    with pytest.raises(TeacherError, match="does not fit"):
        probe_batch_size(_DeviceOfLimitedMemory(1), views=2, needs_depth=False)


def test_out_of_memory_during_the_build_splits_the_batch_and_keeps_the_smaller_size():
    device = _DeviceOfLimitedMemory(24)
    batching = TeacherBatching(device, size=32, reason="given")
    frames = dummy_frames(16, 2, needs_depth=False)
    frames.rgb[:] = np.arange(16, dtype=np.uint8)[:, None, None, None, None]  # each frame its own value
    out = batching.predict(frames)
    assert batching.size == 16
    np.testing.assert_array_equal(out[:, 0, 0, 0, 0], np.arange(16, dtype=np.float32))  # every frame, in order


def test_other_errors_are_not_taken_for_out_of_memory():
    class Broken(_DeviceOfLimitedMemory):
        def predict(self, batch):
            raise ValueError("bad frames")

    with pytest.raises(ValueError, match="bad frames"):
        TeacherBatching(Broken(100), size=8, reason="given").predict(dummy_frames(4, 2, needs_depth=False))

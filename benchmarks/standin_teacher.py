"""A teacher stand-in for benchmarks (and the queue-bound test), never a CLI teacher: it accepts
batches and returns targets at a fixed rate of R view-frames per second, waiting on a timer
without using the CPU, as a GPU makes its host wait. Its targets are constant (finite) maps."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from pipeline.build import BuildConfig
from teacher.base import TeacherBatch, TeacherInfo


class FixedRateTeacher:
    """Returns zero targets at `rate` view-frames per second, sleeping as a GPU makes its host wait."""

    def __init__(self, rate: float, needs_depth: bool):
        self.rate = rate
        self.needs_depth = needs_depth
        self.info = TeacherInfo(name="fixed_rate_standin", version="1", checkpoint_sha256=None, config={"rate": rate})
        self._targets: dict[tuple[int, ...], np.ndarray] = {}

    def predict(self, batch: TeacherBatch) -> np.ndarray:
        b, v, h, w = batch.rgb.shape[:4]
        time.sleep(b * v / self.rate)
        shape = (b, v, 4, h, w)
        if shape not in self._targets:
            self._targets[shape] = np.zeros(shape, np.float32)
        return self._targets[shape]


@dataclass(frozen=True)
class FixedRateTeacherFactory:
    """Picklable: the executor's teacher process builds the stand-in from it."""

    rate: float
    needs_depth: bool = False

    def __call__(self, config: BuildConfig) -> FixedRateTeacher:
        return FixedRateTeacher(self.rate, self.needs_depth)

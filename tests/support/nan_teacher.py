"""A teacher that fails as a broken checkpoint does (tests only): the real sim_depth teacher, with
the targets of one dataset row made NaN (or too large for float16), plugged in by import path as
any teacher of one's own is (`--teacher support.nan_teacher:NAN_AT_ROW_5` or `support.nan_teacher:HUGE_AT_ROW_5`)."""

from __future__ import annotations

import numpy as np

from teacher.base import TeacherBatch, TeacherPlugin
from teacher.sim_depth.teacher import SimDepthTeacher


class BrokenTeacher(SimDepthTeacher):
    def __init__(self, row: int, value: float):
        super().__init__()
        self.row, self.value, self.rows_seen = row, value, 0

    def predict(self, batch: TeacherBatch) -> np.ndarray:
        out = super().predict(batch)
        rows = out.shape[0]
        if self.rows_seen <= self.row < self.rows_seen + rows:
            out[self.row - self.rows_seen, 0, 0, 3, 5] = self.value  # one pixel of the first view's ray_x
        self.rows_seen += rows
        return out


def _plugin(value: float) -> TeacherPlugin:
    return TeacherPlugin(
        name="broken_sim_depth",
        description=f"sim_depth with one pixel of row {BROKEN_ROW} set to {value} (tests)",
        options=(),
        describe=lambda options, target: BrokenTeacher(BROKEN_ROW, value).info,
        build=lambda options, target: BrokenTeacher(BROKEN_ROW, value),
        needs_depth=True,
    )


BROKEN_ROW = 5
NAN_AT_ROW_5 = _plugin(float("nan"))
HUGE_AT_ROW_5 = _plugin(1e9)  # finite in float32, inf in the cache's float16

"""The simulator-depth teacher: ground-truth targets from rendered planar depth."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from teacher.base import BuildTarget, TeacherPlugin
from teacher.sim_depth.teacher import SimDepthTeacher


def _build(options: Mapping[str, Any], target: BuildTarget) -> SimDepthTeacher:
    return SimDepthTeacher()


PLUGIN = TeacherPlugin(
    name="sim_depth",
    description="ground truth from the dataset's depth feature (metric planar z; needs depth per camera)",
    options=(),
    describe=lambda options, target: SimDepthTeacher().info,
    build=_build,
    needs_depth=True,
)

__all__ = ["PLUGIN", "SimDepthTeacher"]

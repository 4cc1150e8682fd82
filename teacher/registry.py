"""Teachers by name, for the CLIs."""

from __future__ import annotations

from pathlib import Path

from cache_schemas.errors import TeacherError
from teacher.base import Teacher

TEACHERS = ("sim_depth", "pi3x")


def build_teacher(name: str, *, checkpoint: Path | None = None, random_init: bool = False, device: str = "cpu", batch_size: int = 16) -> Teacher:
    if name == "sim_depth":
        from teacher.sim_depth import SimDepthTeacher

        return SimDepthTeacher()
    if name == "pi3x":
        from teacher.pi3x.teacher import Pi3XTeacher

        if random_init:
            return Pi3XTeacher.random_init(device=device, batch_size=batch_size)
        if checkpoint is None:
            raise TeacherError("teacher pi3x needs --checkpoint PATH (or --random-init for tests and benchmarks)")
        return Pi3XTeacher.from_checkpoint(checkpoint, device=device, batch_size=batch_size)
    raise TeacherError(f"unknown teacher {name!r}; expected one of {', '.join(TEACHERS)}")

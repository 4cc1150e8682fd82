"""Teachers by name, for the CLIs."""

from __future__ import annotations

from pathlib import Path

from cache_schemas.errors import TeacherError
from teacher.base import Teacher

TEACHERS = ("sim_depth", "pi3x")


def build_teacher(
    name: str,
    *,
    checkpoint: Path | None = None,
    random_init: bool = False,
    size: str = "full",
    device: str = "cpu",
    batch_size: int = 16,
) -> Teacher:
    """`size` picks the pi3x configuration for --random-init ("full" or "tiny", for tests); a
    checkpoint always loads into the full configuration."""
    if random_init and name != "pi3x":
        raise TeacherError("--random-init only applies to the pi3x teacher")
    if name == "sim_depth":
        from teacher.sim_depth import SimDepthTeacher

        return SimDepthTeacher()
    if name == "pi3x":
        from teacher.pi3x import Pi3XConfig, Pi3XTeacher

        if random_init:
            if size not in ("full", "tiny"):
                raise TeacherError(f"unknown pi3x size {size!r}; expected full or tiny")
            config = Pi3XConfig.full() if size == "full" else Pi3XConfig.tiny()
            return Pi3XTeacher.random_init(config, device=device, batch_size=batch_size)
        if checkpoint is None:
            raise TeacherError("teacher pi3x needs --checkpoint PATH (or --random-init for tests and benchmarks)")
        return Pi3XTeacher.from_checkpoint(checkpoint, device=device, batch_size=batch_size)
    raise TeacherError(f"unknown teacher {name!r}; expected one of {', '.join(TEACHERS)}")

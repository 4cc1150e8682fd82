"""Teachers by name, for the CLIs: build one, or only describe it (for a Ray driver, whose workers
build their own on their own devices)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cache_schemas.errors import TeacherError
from teacher.base import Teacher, TeacherInfo

TEACHERS = ("sim_depth", "pi3x")


@dataclass(frozen=True)
class TeacherSpec:
    """A teacher as the command line names it. `size` picks the pi3x configuration for random
    weights ("full", or "tiny" for tests); a checkpoint always loads into the full configuration."""

    name: str
    checkpoint: Path | None = None
    random_init: bool = False
    size: str = "full"
    device: str = "cpu"
    batch_size: int = 16

    def check(self) -> None:
        if self.name not in TEACHERS:
            raise TeacherError(f"unknown teacher {self.name!r}; expected one of {', '.join(TEACHERS)}")
        if self.random_init and self.name != "pi3x":
            raise TeacherError("--random-init only applies to the pi3x teacher")
        if self.name == "pi3x" and not self.random_init and self.checkpoint is None:
            raise TeacherError("teacher pi3x needs --checkpoint PATH (or --random-init for tests and benchmarks)")
        if self.size not in ("full", "tiny"):
            raise TeacherError(f"unknown pi3x size {self.size!r}; expected full or tiny")

    def pi3x_config(self):
        from teacher.pi3x import Pi3XConfig

        return Pi3XConfig.tiny() if self.random_init and self.size == "tiny" else Pi3XConfig.full()


def build_teacher(spec: TeacherSpec) -> Teacher:
    spec.check()
    if spec.name == "sim_depth":
        from teacher.sim_depth import SimDepthTeacher

        return SimDepthTeacher()
    from teacher.pi3x import Pi3XTeacher

    if spec.random_init:
        return Pi3XTeacher.random_init(spec.pi3x_config(), device=spec.device, batch_size=spec.batch_size)
    return Pi3XTeacher.from_checkpoint(spec.checkpoint, device=spec.device, batch_size=spec.batch_size)


def describe_teacher(spec: TeacherSpec) -> TeacherInfo:
    """The info `build_teacher(spec).info` would give, loading no weights and touching no device;
    a checkpoint is still checked (names, shapes) and hashed."""
    spec.check()
    if spec.name == "sim_depth":
        from teacher.sim_depth import SimDepthTeacher

        return SimDepthTeacher().info
    import torch

    from teacher.pi3x import Pi3XNet, Pi3XTeacher, inspect_checkpoint

    config = spec.pi3x_config()
    sha256 = None
    if not spec.random_init:
        with torch.device("meta"):  # names and shapes only
            sha256 = inspect_checkpoint(Pi3XNet(config), spec.checkpoint).sha256
    return Pi3XTeacher.describe(config, sha256, spec.device)

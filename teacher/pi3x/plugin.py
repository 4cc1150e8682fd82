"""How the build names and configures the pi3X teacher: its options, checked, described and built.

Weights come from the released checkpoint (`--checkpoint`: model.safetensors, a Hub snapshot folder
holding it, or hf://yyfz233/Pi3X); `--random-init`
gives seeded random weights for tests and benchmarks (the cache records it and the audit warns),
in the full configuration or, with `--teacher-size tiny`, a small one.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from cache_schemas.errors import TeacherError
from teacher.base import BuildTarget, TeacherInfo, TeacherPlugin
from teacher.weights import CHECKPOINT, RANDOM_INIT, TEACHER_SIZE, Checkpoint, resolve_checkpoint

from .config import Pi3XConfig

OPTIONS = (CHECKPOINT, RANDOM_INIT, TEACHER_SIZE)
WEIGHTS_FILE = "model.safetensors"


def _config(options: Mapping[str, Any]) -> Pi3XConfig:
    """Check the options; a checkpoint always loads into the full configuration."""
    random_init, checkpoint = bool(options.get("random_init")), options.get("checkpoint")
    if random_init and checkpoint is not None:
        raise TeacherError("give either --checkpoint or --random-init for the pi3x teacher, not both")
    if not random_init and checkpoint is None:
        raise TeacherError("teacher pi3x needs --checkpoint PATH (or --random-init for tests and benchmarks)")
    size = options.get("teacher_size") or "full"
    if size != "full" and not random_init:
        raise TeacherError("--teacher-size applies to --random-init only; a checkpoint has the full configuration")
    return Pi3XConfig.tiny() if size == "tiny" else Pi3XConfig.full()


def _checkpoint(options: Mapping[str, Any]) -> Checkpoint:
    return resolve_checkpoint(options["checkpoint"], "pi3x", (WEIGHTS_FILE,))


def describe(options: Mapping[str, Any], target: BuildTarget) -> TeacherInfo:
    """The info the built teacher will have, loading no weights and touching no device; a
    checkpoint is still checked (names, shapes) and hashed."""
    import torch

    from .checkpoint import inspect_checkpoint
    from .model import Pi3XNet
    from .teacher import Pi3XTeacher

    config = _config(options)
    if options.get("random_init"):
        return Pi3XTeacher.describe(config, None, target.device)
    checkpoint = _checkpoint(options)
    with torch.device("meta"):  # names and shapes only
        sha256 = inspect_checkpoint(Pi3XNet(config), checkpoint.file(WEIGHTS_FILE)).sha256
    return Pi3XTeacher.describe(config, sha256, target.device, repo_id=checkpoint.repo_id)


def build(options: Mapping[str, Any], target: BuildTarget):
    from .teacher import Pi3XTeacher

    config = _config(options)
    if options.get("random_init"):
        return Pi3XTeacher.random_init(config, device=target.device, batch_size=target.batch_size)
    checkpoint = _checkpoint(options)
    return Pi3XTeacher.from_checkpoint(
        checkpoint.file(WEIGHTS_FILE), device=target.device, batch_size=target.batch_size, repo_id=checkpoint.repo_id
    )


PLUGIN = TeacherPlugin(
    name="pi3x",
    description="the pi3X geometry teacher (about 1B parameters): raw local points and confidence, per view",
    options=OPTIONS,
    describe=describe,
    build=build,
)

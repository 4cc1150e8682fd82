"""How the build names and configures the Depth Anything 3 teacher: its options, checked, described
and built.

Weights come from a released checkpoint (`--checkpoint`: a Hub folder holding config.json and
model.safetensors, or hf://depth-anything/DA3-SMALL etc.); config.json names the preset, which
--da3-preset may repeat but not contradict. `--random-init` gives seeded random weights for tests
and benchmarks in the --da3-preset configuration (default large, upstream's default model) or,
with `--teacher-size tiny`, a small one.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from cache_schemas.errors import TeacherError
from teacher.base import BuildTarget, TeacherInfo, TeacherOption, TeacherPlugin
from teacher.weights import CHECKPOINT, RANDOM_INIT, TEACHER_SIZE, Checkpoint, resolve_checkpoint

from .config import DEFAULT_RESOLUTION, PRESETS, DA3Config, check_resolution

RANDOM_INIT_PRESET = "large"  # upstream's DepthAnything3 default model_name, da3-large
FILES = ("config.json", "model.safetensors")

PRESET = TeacherOption(
    "da3_preset",
    "da3: the model size (small, base: Apache-2.0 weights; large, giant: CC-BY-NC-4.0). With --checkpoint it must match its "
    "config.json (or be left unset); with --random-init it picks the configuration (default large).",
    kind="choice",
    choices=PRESETS,
)
CONDITION = TeacherOption(
    "da3_condition_on_cameras",
    "da3: feed each view's known K and pose to the network's camera encoder (the frames must carry poses).",
    kind="flag",
    default=False,
)
RESOLUTION = TeacherOption(
    "da3_resolution",
    "da3: the resolution the network runs at (a multiple of 14; upstream's default 504); inputs are resized to it and targets back.",
    kind="int",
    default=DEFAULT_RESOLUTION,
)
OPTIONS = (CHECKPOINT, RANDOM_INIT, TEACHER_SIZE, PRESET, CONDITION, RESOLUTION)


def _resolution(options: Mapping[str, Any]) -> int:
    value = options.get("da3_resolution")
    return check_resolution(DEFAULT_RESOLUTION if value is None else value)


def _random_config(options: Mapping[str, Any]) -> DA3Config:
    """Check the options of a random-init teacher and give its configuration."""
    if options.get("checkpoint") is not None:
        raise TeacherError("give either --checkpoint or --random-init for the da3 teacher, not both")
    preset = options.get("da3_preset")
    if (options.get("teacher_size") or "full") == "tiny":
        if preset is not None:
            raise TeacherError("--da3-preset picks a full-size configuration; leave it unset with --teacher-size tiny")
        return DA3Config.tiny()
    return DA3Config.from_preset(preset or RANDOM_INIT_PRESET)


def _checkpoint(options: Mapping[str, Any]) -> Checkpoint:
    if options.get("checkpoint") is None:
        raise TeacherError(
            "teacher da3 needs --checkpoint (a Hub folder or hf://depth-anything/DA3-...) or --random-init for tests and benchmarks"
        )
    if (options.get("teacher_size") or "full") != "full":
        raise TeacherError("--teacher-size applies to --random-init only; a checkpoint has its preset's configuration")
    return resolve_checkpoint(options["checkpoint"], "da3", FILES)


def describe(options: Mapping[str, Any], target: BuildTarget) -> TeacherInfo:
    """The info the built teacher will have, loading no weights and touching no device; a
    checkpoint is still checked (config.json, key names and shapes on the meta device) and hashed."""
    import torch

    from .checkpoint import checkpoint_files, inspect_checkpoint, read_preset
    from .model import DA3Net
    from .teacher import DA3Teacher

    resolution, condition = _resolution(options), bool(options.get("da3_condition_on_cameras"))
    if options.get("random_init"):
        return DA3Teacher.describe(_random_config(options), None, target.device, resolution=resolution, condition_on_cameras=condition)
    checkpoint = _checkpoint(options)
    preset = read_preset(checkpoint_files(checkpoint.path)[0], options.get("da3_preset"))
    config = DA3Config.from_preset(preset)
    with torch.device("meta"):  # names and shapes only
        sha256 = inspect_checkpoint(DA3Net(config), checkpoint.path, preset).sha256
    return DA3Teacher.describe(
        config, sha256, target.device, resolution=resolution, condition_on_cameras=condition, repo_id=checkpoint.repo_id
    )


def build(options: Mapping[str, Any], target: BuildTarget):
    from .teacher import DA3Teacher

    resolution, condition = _resolution(options), bool(options.get("da3_condition_on_cameras"))
    common = {"device": target.device, "batch_size": target.batch_size, "resolution": resolution, "condition_on_cameras": condition}
    if options.get("random_init"):
        return DA3Teacher.random_init(_random_config(options), **common)
    checkpoint = _checkpoint(options)
    return DA3Teacher.from_checkpoint(checkpoint.path, preset=options.get("da3_preset"), repo_id=checkpoint.repo_id, **common)


PLUGIN = TeacherPlugin(
    name="da3",
    description="the Depth Anything 3 multi-view geometry teacher (small 34M to giant 1.1B parameters): depth and confidence, rays from K",
    options=OPTIONS,
    describe=describe,
    build=build,
)

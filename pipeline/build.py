"""A cache build as data (`BuildConfig`) and the cache's preparation (create, or reopen to resume).

The steps that turn shards into written shards are in pipeline/steps.py; the executors that run
them over the shards left to do are in pipeline/executors/.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
from dataclasses import dataclass
from pathlib import Path

from cache_schemas.camera import ImageTransform
from cache_schemas.errors import CacheError
from cache_schemas.format import Cache, check_fingerprint, create_cache, open_cache
from cache_schemas.profiles import DatasetProfile
from pipeline.sources.lerobot_source import LeRobotSource
from teacher.base import Teacher, TeacherInfo
from teacher.registry import TeacherSpec, build_teacher, describe_teacher


@dataclass(frozen=True)
class BuildConfig:
    dataset_root: Path
    profile: DatasetProfile
    out: Path
    teacher: TeacherSpec = TeacherSpec("sim_depth")  # name, its own options, device and batch size
    output_transform: str = "none"
    shard_size: int = 64
    with_rgb: bool = True
    repo_id: str | None = None

    def make_source(self) -> LeRobotSource:
        return LeRobotSource(self.dataset_root, self.profile, repo_id=self.repo_id)

    def make_teacher(self) -> Teacher:
        return build_teacher(self.teacher)

    def describe_teacher(self) -> TeacherInfo:
        """What the teacher will record, without loading it (for a driver whose workers load it)."""
        return describe_teacher(self.teacher)

    @property
    def num_views(self) -> int:
        return len(self.profile.cameras)

    def with_teacher_batch_size(self, batch_size: int) -> BuildConfig:
        """This build, its teacher built to run `batch_size` view-frames per call."""
        target = dataclasses.replace(self.teacher.target, batch_size=batch_size)
        return dataclasses.replace(self, teacher=dataclasses.replace(self.teacher, target=target))


def cache_attrs(config: BuildConfig, source: LeRobotSource, teacher: TeacherInfo) -> dict:
    out_t = ImageTransform.parse(config.output_transform)
    cameras = {}
    for cam in config.profile.cameras:
        cache_from_pinhole = cam.transform.then(out_t)
        cameras[cam.name] = {
            "stored_from_pinhole": cam.transform.value,
            "output_transform": out_t.value,
            "cache_from_pinhole": cache_from_pinhole.value,
            "handedness": cache_from_pinhole.handedness,
        }
    return {
        "teacher": teacher.as_attrs(),
        "dataset": source.describe(),
        "conventions": {
            "pixel_centre": 0.5,
            "camera_frame": "opencv",
            "pose": "camera_to_world",
            "depth_kind": teacher.depth_kind,
            "cameras": cameras,
        },
        "tool_version": importlib.metadata.version("g3vla"),
    }


def create_skeleton(config: BuildConfig, source: LeRobotSource, teacher: TeacherInfo) -> None:
    """The empty cache of this build at config.out (pipeline/lock.py calls it under its lock)."""
    create_cache(
        config.out,
        num_frames=source.num_frames,
        cameras=[c.name for c in config.profile.cameras],
        shard_size=config.shard_size,
        with_rgb=config.with_rgb,
        attrs=cache_attrs(config, source, teacher),
    )


def open_for_build(config: BuildConfig, source: LeRobotSource, teacher: TeacherInfo) -> Cache:
    """The cache at config.out, to fill or resume, when it was started by the same build."""
    cache = open_cache(config.out, mode="r+", require_complete=False)
    check_fingerprint(cache, source.fingerprint(), str(config.dataset_root))
    _check_same_build(cache, config, teacher)
    return cache


def _check_same_build(cache: Cache, config: BuildConfig, teacher: TeacherInfo) -> None:
    """A resumed build must produce what the first one started: same teacher, layout and options."""
    a = cache.attrs
    mismatches = []
    if a["teacher"] != json.loads(json.dumps(teacher.as_attrs())):
        mismatches.append(
            f"teacher {a['teacher']['name']} (sha256 {a['teacher']['checkpoint_sha256']}) "
            f"vs {teacher.name} (sha256 {teacher.checkpoint_sha256}) or its configuration"
        )
    if a["shard_size"] != config.shard_size:
        mismatches.append(f"shard size {a['shard_size']} vs {config.shard_size}")
    if a["cameras"] != [c.name for c in config.profile.cameras]:
        mismatches.append(f"cameras {a['cameras']} vs {[c.name for c in config.profile.cameras]}")
    if bool(a["has_rgb"]) != config.with_rgb:
        mismatches.append("rgb storage differs")
    if any(c["output_transform"] != config.output_transform for c in a["conventions"]["cameras"].values()):
        mismatches.append("output transform differs")
    if _profile_without_origin(a["dataset"]["profile"]) != _profile_without_origin(json.loads(json.dumps(config.profile.as_attrs()))):
        mismatches.append(f"dataset profile {config.profile.name} differs (camera keys, transforms, or calibration and its tables)")
    if mismatches:
        raise CacheError(f"{cache.path} was started by a different build ({'; '.join(mismatches)}); use a new output path")


def _profile_without_origin(profile: dict) -> dict:
    """The profile as it decides the cache's numbers; where its file lies does not."""
    return {k: v for k, v in profile.items() if k != "origin"}

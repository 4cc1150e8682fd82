"""A cache build as data (`BuildConfig`), its preparation, and the shard function every executor runs.

The shard is the unit of work: read its frames, convert, run the teacher, write, mark done.
`ShardWorker` holds what one process needs (source, teacher, open cache) and is built from the
config alone, so a Ray worker constructs its own from the same config as the local executor.
"""

from __future__ import annotations

import importlib.metadata
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from cache_schemas.camera import ImageTransform
from cache_schemas.errors import CacheError
from cache_schemas.format import RESOLUTION, Cache, check_fingerprint, create_cache, open_cache
from pipeline.convert import ConvertedBatch, convert_batch
from pipeline.sources.lerobot_source import FrameBatch, LeRobotSource
from cache_schemas.profiles import DatasetProfile
from pipeline.writer import write_shard
from teacher.base import Teacher, TeacherBatch, TeacherInfo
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


@dataclass
class StageTimes:
    """Seconds spent per stage, summed over shards (for the build report)."""

    read: float = 0.0
    convert: float = 0.0
    teacher: float = 0.0
    write: float = 0.0
    frames: int = 0
    extra: dict[str, float] = field(default_factory=dict)

    def add(self, other: StageTimes) -> None:
        self.read += other.read
        self.convert += other.convert
        self.teacher += other.teacher
        self.write += other.write
        self.frames += other.frames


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


def prepare_cache(config: BuildConfig, source: LeRobotSource, teacher: TeacherInfo) -> Cache:
    """Create the cache, or reopen it to resume when it was started by the same build."""
    if config.out.is_file():
        raise CacheError(f"output path {config.out} is a file; give a folder path for the cache")
    if not config.out.exists():
        create_cache(
            config.out,
            num_frames=source.num_frames,
            cameras=[c.name for c in config.profile.cameras],
            shard_size=config.shard_size,
            with_rgb=config.with_rgb,
            attrs=cache_attrs(config, source, teacher),
        )
    cache = open_cache(config.out, mode="r+", require_complete=False)
    check_fingerprint(cache, source.fingerprint(), str(config.dataset_root))
    _check_same_build(cache, config, teacher)
    return cache


def _check_same_build(cache: Cache, config: BuildConfig, teacher: TeacherInfo) -> None:
    """A resumed build must produce what the first one started: same teacher, layout and options."""
    a = cache.attrs
    mismatches = []
    if a["teacher"] != json.loads(json.dumps(teacher.as_attrs())):
        mismatches.append(f"teacher {a['teacher']['name']} (sha256 {a['teacher']['checkpoint_sha256']}) vs {teacher.name} (sha256 {teacher.checkpoint_sha256}) or its configuration")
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


class ShardWorker:
    """Everything one process needs to turn shard numbers into written, done shards."""

    def __init__(self, config: BuildConfig, cache: Cache | None = None, source: LeRobotSource | None = None, teacher: Teacher | None = None):
        """Builds what is not given from `config`; the CLI passes the source and teacher it already
        opened to prepare the cache, so a 1B-parameter teacher is loaded once."""
        self.config = config
        self.source = source if source is not None else config.make_source()
        self.teacher = teacher if teacher is not None else config.make_teacher()
        if not self.teacher.uses_torch:
            # lerobot's decoder makes small torch copies per frame; with torch's intra-op pool on
            # every core they contend with the teacher's thread and ran ~30x slower here (measured).
            torch.set_num_threads(1)
        self.cache = cache if cache is not None else open_cache(config.out, mode="r+", require_complete=False)
        self.output_transform = ImageTransform.parse(config.output_transform)

    # The three stages of a shard; the local executor runs them in three threads, one shard apart,
    # so decoding, the teacher and compression overlap (and a GPU teacher never waits on a write).

    def read(self, shard: int, times: StageTimes) -> FrameBatch:
        t0 = time.perf_counter()
        start, stop = self.cache.shard_bounds(shard)
        batch = self.source.read(start, stop, with_depth=self.teacher.needs_depth)
        times.read += time.perf_counter() - t0
        return batch

    def compute(self, batch: FrameBatch, times: StageTimes) -> tuple[ConvertedBatch, np.ndarray]:
        """Convert to the cache's frames and run the teacher."""
        t0 = time.perf_counter()
        frames = convert_batch(batch, self.config.profile, self.output_transform, RESOLUTION)
        t1 = time.perf_counter()
        targets = self._targets(frames)
        times.convert += t1 - t0
        times.teacher += time.perf_counter() - t1
        return frames, targets

    def write(self, shard: int, batch: FrameBatch, frames: ConvertedBatch, targets: np.ndarray, times: StageTimes) -> None:
        """Write shard `shard` and mark it done."""
        t0 = time.perf_counter()
        write_shard(self.cache, shard, batch, frames, targets)
        times.write += time.perf_counter() - t0
        times.frames += len(batch.index)

    def run(self, shard: int) -> StageTimes:
        """All three stages of one shard, in this thread."""
        times = StageTimes()
        batch = self.read(shard, times)
        frames, targets = self.compute(batch, times)
        self.write(shard, batch, frames, targets, times)
        return times

    def _targets(self, frames: ConvertedBatch) -> np.ndarray:
        return self.teacher.predict(TeacherBatch(rgb=frames.rgb, K=frames.K, depth=frames.depth, valid=frames.valid))

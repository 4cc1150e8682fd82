"""The build as three small steps over shards, which every executor runs (datatrove-style):

    ReadStep     shard -> ShardFrames        CPU: read rows, decode video, convert to cache frames
    TeacherStep  frames of many shards -> targets   device: the teacher, batched across shards
    WriteStep    ShardFrames + targets -> a shard written and marked done   CPU: encode, compress, fsync

A shard is the unit that is written and marked done (cache_schemas/shard_writes.py: data, fsync,
then the mark), so an executor may cut the teacher's batches across shards however it likes: the
bytes of a shard depend only on its frames (the teachers are batch-invariant; tests check it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from cache_schemas.camera import ImageTransform
from cache_schemas.format import RESOLUTION, Cache, open_cache
from pipeline.build import BuildConfig
from pipeline.convert import ConvertedBatch, convert_batch
from pipeline.sources.lerobot_source import FrameBatch
from pipeline.writer import write_shard
from teacher.base import Teacher, TeacherBatch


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


@dataclass
class ShardFrames:
    """One shard read and converted: the rows' indices and their frames in the cache's convention."""

    shard: int
    rows: FrameBatch  # the rows' indices; the decoded frames are dropped once converted
    frames: ConvertedBatch
    times: StageTimes

    @property
    def num_rows(self) -> int:
        return len(self.rows.index)

    def teacher_batch(self) -> TeacherBatch:
        """What the teacher sees (the stored-image rule: exactly the cache's frames)."""
        f = self.frames
        return TeacherBatch(rgb=f.rgb, K=f.K, depth=f.depth, valid=f.valid)


class ReadStep:
    """shard -> ShardFrames. Opens the dataset once per process."""

    def __init__(self, config: BuildConfig, cache: Cache | None = None):
        self.config = config
        self.source = config.make_source()
        self.cache = cache if cache is not None else open_cache(config.out, mode="r+", require_complete=False)
        self.output_transform = ImageTransform.parse(config.output_transform)

    def __call__(self, shard: int, with_depth: bool) -> ShardFrames:
        times = StageTimes()
        t0 = time.perf_counter()
        start, stop = self.cache.shard_bounds(shard)
        batch = self.source.read(start, stop, with_depth=with_depth)
        t1 = time.perf_counter()
        frames = convert_batch(batch, self.config.profile, self.output_transform, RESOLUTION)
        times.read, times.convert = t1 - t0, time.perf_counter() - t1
        rows = FrameBatch(batch.index, batch.episode_index, batch.frame_index, cameras={})
        return ShardFrames(shard, rows, frames, times)


class TeacherStep:
    """Frames of one or many shards -> their targets, in one teacher call per batch."""

    def __init__(self, teacher: Teacher):
        self.teacher = teacher

    def __call__(self, batch: TeacherBatch) -> np.ndarray:
        """(B, V, ...) frames -> float32 targets (B, V, 4, H, W)."""
        return self.teacher.predict(batch)


class WriteStep:
    """ShardFrames + targets -> the shard written, fsynced and marked done."""

    def __init__(self, config: BuildConfig, cache: Cache | None = None):
        self.cache = cache if cache is not None else open_cache(config.out, mode="r+", require_complete=False)

    def __call__(self, item: ShardFrames, targets: np.ndarray) -> StageTimes:
        t0 = time.perf_counter()
        write_shard(self.cache, item.shard, item.rows, item.frames, targets)
        item.times.write += time.perf_counter() - t0
        item.times.frames += item.num_rows
        return item.times


def concat_batches(batches: list[TeacherBatch]) -> TeacherBatch:
    """Frames of several shards as one teacher batch (the order kept)."""
    if len(batches) == 1:
        return batches[0]
    depth = None if batches[0].depth is None else np.concatenate([b.depth for b in batches])
    return TeacherBatch(
        rgb=np.concatenate([b.rgb for b in batches]),
        K=np.concatenate([b.K for b in batches]),
        depth=depth,
        valid=np.concatenate([b.valid for b in batches]),
    )


def slice_batch(batch: TeacherBatch, start: int, stop: int) -> TeacherBatch:
    return TeacherBatch(
        rgb=batch.rgb[start:stop],
        K=batch.K[start:stop],
        depth=None if batch.depth is None else batch.depth[start:stop],
        valid=batch.valid[start:stop],
    )

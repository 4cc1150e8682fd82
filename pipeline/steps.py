"""The build as three small steps, which every executor runs (datatrove's shape):

    ReadStep     CPU      todo records -> frames: read rows, decode video, convert to cache frames
    TeacherStep  device   frames -> + targets, batched across shards into the teacher's batch size
    WriteStep    CPU      + targets -> the shard written, fsynced and marked done

Every step has one contract: a list of `ShardRecord`s in, the same records (advanced) out. Each
declares where it runs (`on_device`: the teacher's device, else one CPU core) and how many rows it
takes per call (`rows_per_call`: None is one whole shard). A step is built from the build's config
(it pickles small) and opens what it needs with `open()` in the process that runs it.

A shard is the unit that is written and marked done (cache_schemas/shard_writes.py: data, fsync,
then the mark), so an executor may cut the teacher's batches across shards however it likes.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod

from cache_schemas.camera import ImageTransform
from cache_schemas.errors import TeacherError
from cache_schemas.format import RESOLUTION, Cache, open_cache
from pipeline.build import BuildConfig
from pipeline.convert import convert_batch
from pipeline.record import ShardRecord, join
from pipeline.teacher_batch import TeacherBatching, choose_batch_size
from pipeline.writer import write_shard


class Step(ABC):
    on_device: bool = False  # runs where the teacher runs; else on one CPU core

    def __init__(self, config: BuildConfig):
        self.config = config

    @property
    def rows_per_call(self) -> int | None:
        """Rows per call, cut across shards; None: one whole shard per call."""
        return None

    def open(self, cache: Cache | None = None) -> None:
        """Open what the step needs, in the process that runs it (`cache`: one already open)."""

    @abstractmethod
    def __call__(self, records: list[ShardRecord]) -> list[ShardRecord]:
        """The records, advanced by this step."""


class ReadStep(Step):
    """todo -> frames in the cache's convention (depth too, for a teacher that needs it)."""

    def open(self, cache: Cache | None = None) -> None:
        self.source = self.config.make_source()
        self.output_transform = ImageTransform.parse(self.config.output_transform)
        self.with_depth = self.config.teacher.plugin.needs_depth

    def __call__(self, records: list[ShardRecord]) -> list[ShardRecord]:
        return [self._read(r) for r in records]

    def _read(self, record: ShardRecord) -> ShardRecord:
        t0 = time.perf_counter()
        batch = self.source.read(record.start, record.stop, with_depth=self.with_depth)
        t1 = time.perf_counter()
        frames = convert_batch(batch, self.config.profile, self.output_transform, RESOLUTION)
        record.times.read, record.times.convert = t1 - t0, time.perf_counter() - t1
        record.index, record.episode_index, record.frame_index = batch.index, batch.episode_index, batch.frame_index
        record.rgb, record.depth, record.K, record.c2w = frames.rgb, frames.depth, frames.K, frames.c2w
        return record


class TeacherStep(Step):
    """frames -> + targets, in one teacher call for all the records given (runs of many shards'
    rows); the depth, the teacher's input only, is dropped."""

    on_device = True

    def __init__(self, config: BuildConfig, batch_size: int | None = None):
        """`batch_size`: view-frames per call (None: probed on a GPU, a default on the CPU). Checked
        here, when the executor is made, so a bad one is refused before the cache is created."""
        if batch_size is not None and batch_size < 1:
            raise TeacherError(f"--batch-size must be at least 1, got {batch_size}")
        super().__init__(config)
        self.batch_size = batch_size
        self.batching: TeacherBatching | None = None

    @property
    def rows_per_call(self) -> int:
        size = self.batching.size if self.batching is not None else self.batch_size
        if size is None:
            raise RuntimeError("the teacher's batch size is known once it is opened")
        return max(1, size // self.config.num_views)

    def open(self, cache: Cache | None = None) -> None:
        self.batching = choose_batch_size(self.config, self.batch_size)

    def __call__(self, records: list[ShardRecord]) -> list[ShardRecord]:
        t0 = time.perf_counter()
        targets = self.batching.predict(join(records))
        seconds, rows = time.perf_counter() - t0, sum(r.num_rows for r in records)
        at = 0
        for r in records:
            r.targets, r.depth = targets[at : at + r.num_rows], None
            r.times.teacher += seconds * r.num_rows / rows
            at += r.num_rows
        return records


class WriteStep(Step):
    """+ targets -> the shard written, fsynced and marked done; the record keeps only its times."""

    def open(self, cache: Cache | None = None) -> None:
        self.cache = cache if cache is not None else open_cache(self.config.out, mode="r+", require_complete=False)

    def __call__(self, records: list[ShardRecord]) -> list[ShardRecord]:
        return [self._write(r) for r in records]

    def _write(self, record: ShardRecord) -> ShardRecord:
        t0 = time.perf_counter()
        write_shard(self.cache, record)
        record.times.write += time.perf_counter() - t0
        record.times.frames += record.num_rows
        return ShardRecord(record.shard, record.start, record.stop, times=record.times)


def build_steps(config: BuildConfig, batch_size: int | None = None) -> list[Step]:
    return [ReadStep(config), TeacherStep(config, batch_size), WriteStep(config)]


def run_records(steps: list[Step], records: list[ShardRecord]) -> list[ShardRecord]:
    """Records through every step in turn, in this process (the steps already open)."""
    for step in steps:
        records = step(records)
    return records

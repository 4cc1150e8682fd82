"""What every executor shares, as datatrove's PipelineExecutor: the orchestration of a build.

`PipelineExecutor.build()` opens the dataset, checks its calibration and the executor's resources,
takes the build lock (creating the cache under it, or reopening it to resume), skips the shards
already marked done and times the rest. Each executor only implements `run(records)`: schedule the
steps of pipeline/steps.py over the shards' todo records. The completion marker is the WriteStep's
(the cache's shard-writing protocol: data, fsync, then the mark), so no executor can mark a shard
it has not made durable.
"""

from __future__ import annotations

import sys
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass

from cache_schemas.build_times import append_build_run
from cache_schemas.errors import TeacherError
from cache_schemas.format import Cache
from pipeline.build import BuildConfig, create_skeleton, open_for_build
from pipeline.lock import build_lock
from pipeline.record import ShardRecord, StageTimes
from pipeline.steps import Step, build_steps


class Tally:
    """The shards done so far: their summed stage times, a progress bar, how long the first one
    took to be done (the stage processes' or actors' start-up is in it) and, where an executor
    reports its reads, the most shards read and not yet done at one time."""

    def __init__(self, todo: list[ShardRecord], desc: str, progress: bool):
        from tqdm import tqdm

        self.times, self.t0 = StageTimes(), time.perf_counter()
        self.first_shard_s, self.first_shard_frames = 0.0, 0
        self.in_flight = self.peak_in_flight = 0
        self.bar = tqdm(total=sum(r.num_rows for r in todo), unit="frame", desc=desc, disable=not progress)

    def read(self) -> None:
        """A shard was read (an executor that streams shards says so; the others never do)."""
        self.in_flight += 1
        self.peak_in_flight = max(self.peak_in_flight, self.in_flight)

    def done(self, record: ShardRecord) -> None:
        if not self.times.frames:
            self.first_shard_s, self.first_shard_frames = time.perf_counter() - self.t0, record.times.frames
        self.in_flight = max(0, self.in_flight - 1)
        self.times.add(record.times)
        self.bar.update(record.num_rows)

    def __enter__(self) -> Tally:
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()


@dataclass
class BuildReport:
    """What a build run did, for its caller: the command prints `summary()`; the start-up and
    read-ahead fields are there for who measures an executor (benchmarks/bench_build.py takes the
    first shard out of a throughput, tests check the local executor's bound on shards in flight)."""

    frames: int
    elapsed_s: float  # the shards' phase
    setup_s: float  # dataset, calibration check, cache preparation
    times: StageTimes
    resumed_shards: int
    num_shards: int
    first_shard_s: float = 0.0  # from the start of the shards' phase to the first shard done: the stages' start-up is in it
    first_shard_frames: int = 0  # that shard's frames
    peak_in_flight: int = 0  # the most shards read and not yet written at one time (local executor; 0 where not counted)

    def summary(self) -> str:
        t = self.times
        rate = self.frames / self.elapsed_s if self.elapsed_s > 0 else float("nan")
        return (
            f"built {self.frames} frames in {self.elapsed_s:.1f} s ({rate:.1f} frames/s; setup {self.setup_s:.1f} s); "
            f"stage seconds (summed over processes): "
            f"read {t.read:.1f}, convert {t.convert:.1f}, teacher {t.teacher:.1f}, write {t.write:.1f}"
        )


class PipelineExecutor(ABC):
    """Runs a build's steps over its shards; subclasses say how (here, in processes, on Ray)."""

    name: str = "executor"
    teacher_runs_here: bool = True  # False where workers elsewhere (a Ray cluster) run the teacher

    def __init__(self, config: BuildConfig, *, batch_size: int | None = None, progress: bool = True, repair: bool = False):
        """`batch_size`: the teacher's view-frames per call (None: probed on a GPU, a default on the
        CPU). `repair`: first verify the cache and clear its damaged shards, so they are rebuilt."""
        self.config = config
        self.steps: list[Step] = build_steps(config, batch_size)
        self.progress = progress
        self.repair = repair
        self.cache: Cache | None = None

    def build(self) -> BuildReport:
        t0 = time.perf_counter()
        source = self.config.make_source()
        source.check_calibration()
        self.check_resources(source.num_frames)
        # Only described here: the teacher is loaded where it runs (its own process or Ray actor).
        teacher = self.config.describe_teacher()
        with build_lock(self.config.out, create=lambda: create_skeleton(self.config, source, teacher)):
            self.cache = open_for_build(self.config, source, teacher)
            # Release the dataset before the shards run; rebinding (not `del`) also clears the reference held by the
            # `create` lambda, which build_lock has already called, so the lambda is never called with None.
            source = None
            if self.repair:
                from pipeline.repair import clear_damaged_shards

                self.log(f"repair: rebuilding damaged shards {clear_damaged_shards(self.cache, progress=self.progress) or 'none'}")
            todo = self.todo(self.cache)
            resumed = self.cache.num_shards - len(todo)
            if resumed:
                self.log(f"resuming: {resumed} of {self.cache.num_shards} shards already done")
            t1 = time.perf_counter()
            tally = self.run(todo) if todo else None
            elapsed = time.perf_counter() - t1
        if tally is None:
            return BuildReport(0, elapsed, t1 - t0, StageTimes(), resumed, self.cache.num_shards)
        self.record_times(tally.times)
        return BuildReport(
            tally.times.frames,
            elapsed,
            t1 - t0,
            tally.times,
            resumed,
            self.cache.num_shards,
            tally.first_shard_s,
            tally.first_shard_frames,
            tally.peak_in_flight,
        )

    def record_times(self, times: StageTimes) -> None:
        """The teacher's speed on this run, for `g3vla-cache compare` (cache_schemas/build_times.py)."""
        target = self.config.teacher.target
        append_build_run(
            self.cache.path,
            {
                "frames": times.frames,
                "teacher_s": times.teacher,
                "executor": self.name,
                "device": target.device,
                "views": len(self.cache.cameras),
                "at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            },
        )

    def check_resources(self, num_frames: int) -> None:
        """Raise a one-line error, before the cache exists, when this machine cannot run the build
        as configured: the teacher's device (executors that run it here), an executor's shared
        memory for the shards in flight."""
        if self.teacher_runs_here:
            check_device(self.config.teacher.target.device)

    @staticmethod
    def todo(cache: Cache) -> list[ShardRecord]:
        """A todo record per shard not yet marked done, in order (a done shard is never rewritten)."""
        return [ShardRecord.todo(s, *cache.shard_bounds(s)) for s in map(int, (~cache.done_mask()).nonzero()[0])]

    @abstractmethod
    def run(self, todo: list[ShardRecord]) -> Tally:
        """Run every step over every record of `todo`, each shard written and marked done."""

    def log(self, message: str) -> None:
        print(message, file=sys.stderr, flush=True)


def check_device(device: str) -> None:
    """The teacher's --device exists on this machine."""
    import torch

    try:
        parsed = torch.device(device)
    except (RuntimeError, ValueError):
        raise TeacherError(f"--device {device!r} is not a device (cpu, cuda, cuda:N)") from None
    if parsed.type == "cuda" and not torch.cuda.is_available():
        raise TeacherError(f"--device {device} asked for, but this machine has no CUDA device")
    if parsed.type == "cuda" and parsed.index is not None and parsed.index >= torch.cuda.device_count():
        raise TeacherError(f"--device {device} asked for, but this machine has {torch.cuda.device_count()} CUDA device(s)")

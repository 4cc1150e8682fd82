"""What every executor shares, as datatrove's PipelineExecutor: the orchestration of a build.

`PipelineExecutor.build()` opens the dataset, checks its calibration, creates the cache (or reopens
it to resume), takes the build lock, skips the shards already marked done, times the rest and
audits the result. Each executor only implements `run(shards)`: run the steps of pipeline/steps.py
over the shards it is given. The completion marker is the WriteStep's (the cache's shard-writing
protocol: data, fsync, then the mark), so no executor can mark a shard it has not made durable.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass

from cache_schemas.format import Cache, open_cache
from pipeline.build import BuildConfig, prepare_cache
from pipeline.lock import build_lock
from pipeline.steps import StageTimes


@dataclass
class BuildReport:
    frames: int
    elapsed_s: float  # the shards' phase
    setup_s: float  # dataset, calibration check, cache preparation
    times: StageTimes
    resumed_shards: int
    num_shards: int
    audit: str  # the audit's short report of the finished cache

    def summary(self) -> str:
        t = self.times
        rate = self.frames / self.elapsed_s if self.elapsed_s > 0 else float("nan")
        return (
            f"built {self.frames} frames in {self.elapsed_s:.1f} s ({rate:.1f} frames/s; setup {self.setup_s:.1f} s); "
            f"stage seconds (summed over processes): read {t.read:.1f}, convert {t.convert:.1f}, teacher {t.teacher:.1f}, write {t.write:.1f}"
        )


class PipelineExecutor(ABC):
    """Runs a build's steps over its shards; subclasses say how (processes here, Ray on a cluster)."""

    name: str = "executor"

    def __init__(self, config: BuildConfig, progress: bool = True, repair: bool = False):
        """`repair`: first verify the cache and clear its damaged shards, so they are rebuilt."""
        self.config = config
        self.progress = progress
        self.repair = repair
        self.cache: Cache | None = None

    def build(self) -> BuildReport:
        t0 = time.perf_counter()
        source = self.config.make_source()
        source.check_calibration()
        # Only described here: the teacher is loaded where it runs (its own process or Ray actor).
        self.cache = prepare_cache(self.config, source, self.config.describe_teacher())
        del source
        with build_lock(self.config.out):
            if self.repair:
                from pipeline.repair import clear_damaged_shards

                self.log(f"repair: rebuilding damaged shards {clear_damaged_shards(self.cache, progress=self.progress) or 'none'}")
            todo = self.shards_to_do(self.cache)
            resumed = self.cache.num_shards - len(todo)
            if resumed:
                self.log(f"resuming: {resumed} of {self.cache.num_shards} shards already done")
            t1 = time.perf_counter()
            times = self.run(todo) if todo else StageTimes()
            elapsed = time.perf_counter() - t1
        return BuildReport(times.frames, elapsed, t1 - t0, times, resumed, self.cache.num_shards, _audit(self.config))

    @staticmethod
    def shards_to_do(cache: Cache) -> list[int]:
        """Shards not yet marked done, in order (a done shard is never rewritten)."""
        return [int(s) for s in (~cache.done_mask()).nonzero()[0]]

    @abstractmethod
    def run(self, shards: list[int]) -> StageTimes:
        """Read, run the teacher on and write every shard of `shards`, marking each done."""

    def log(self, message: str) -> None:
        print(message, file=sys.stderr, flush=True)


def one_core_per_process() -> None:
    """A CPU stage process (or Ray actor) gets one core: lerobot's decoder makes small torch copies
    per frame, and torch's intra-op pool on every core made them contend with the other stages
    (measured about 30x slower)."""
    import torch

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)


def gpu_replicas(resources: dict[str, float], num_gpus_per_worker: float) -> int:
    """How many teacher replicas of `num_gpus_per_worker` GPUs each a Ray cluster holds (at least one)."""
    return max(1, int(resources.get("GPU", 0) / num_gpus_per_worker))


def shard_rows(cache: Cache, shards: list[int]) -> int:
    return sum(stop - start for start, stop in map(cache.shard_bounds, shards))


def _audit(config: BuildConfig) -> str:
    from diagnostics.audit import audit_cache, format_report

    return format_report(audit_cache(open_cache(config.out)))


def with_teacher_batch_size(config: BuildConfig, batch_size: int) -> BuildConfig:
    """The config whose teacher is built to run `batch_size` view-frames per call."""
    target = dataclasses.replace(config.teacher.target, batch_size=batch_size)
    return dataclasses.replace(config, teacher=dataclasses.replace(config.teacher, target=target))


def make_executor(name: str, config: BuildConfig, *, workers: int | None = None, batch_size: int | None = None, progress: bool = True, repair: bool = False, address: str | None = None, num_gpus_per_worker: float = 0.0) -> PipelineExecutor:
    """The executor the command line names: "local" (stage processes) or "ray" (a Ray cluster)."""
    if name == "local":
        from pipeline.executors.local import LocalExecutor

        return LocalExecutor(config, workers=workers, batch_size=batch_size, progress=progress, repair=repair)
    ray_options = {"workers": workers, "batch_size": batch_size, "progress": progress, "repair": repair, "address": address, "num_gpus_per_worker": num_gpus_per_worker}
    if name == "ray":
        from pipeline.executors.ray_data import RayDataExecutor

        return RayDataExecutor(config, **ray_options)
    if name == "ray-actors":  # the hand-made actor pool Ray Data replaced, kept for benchmarks/bench_ray.py
        from pipeline.executors.ray_executor import RayExecutor

        return RayExecutor(config, **ray_options)
    raise ValueError(f"unknown executor {name!r}")

"""Ray Data executor: the build's steps as a Ray Data streaming pipeline, for clusters.

    shards -> map_batches(ReadShards)    CPU actors: read + decode + convert, one shard per call
           -> map_batches(TeacherShards) the teacher's actors (one per GPU), a batch of shards per call
           -> map_batches(WriteShards)   CPU actors: encode + compress + write + mark done

Ray Data streams the shards through the three pools with its own backpressure (a stage whose
output is not consumed stops being fed), so the teacher runs while other shards are decoded and
written, and memory is bounded by Ray Data's object-store budget, not by the dataset. A shard stays
the unit of work (one row of the pipeline), so it is written and marked done exactly as with the
local executor. Ray Data restarts an actor that dies and retries its task (actor fault tolerance is
on by default); a shard's write is idempotent.
"""

from __future__ import annotations

import logging
import time

import numpy as np
from tqdm import tqdm

from pipeline.build import BuildConfig
from pipeline.convert import ConvertedBatch
from pipeline.executors.base import gpu_replicas, one_core_per_process, shard_rows
from pipeline.executors.ray_cluster import RayClusterExecutor
from pipeline.executors.teacher_batch import choose_batch_size
from pipeline.sources.lerobot_source import FrameBatch
from pipeline.steps import ReadStep, ShardFrames, StageTimes, TeacherStep, WriteStep, concat_batches
from teacher.base import TeacherBatch

class ReadShards:
    def __init__(self, config: BuildConfig, with_depth: bool):
        one_core_per_process()
        self.read, self.with_depth = ReadStep(config), with_depth

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        item = self.read(int(batch["shard"][0]), self.with_depth)
        f = item.frames
        row = {"shard": item.shard, "index": item.rows.index, "episode_index": item.rows.episode_index, "frame_index": item.rows.frame_index,
               "rgb": f.rgb, "K": f.K, "c2w": f.c2w, "valid": f.valid, "read_s": item.times.read, "convert_s": item.times.convert}
        if f.depth is not None:
            row["depth"] = f.depth
        return {k: np.expand_dims(np.asarray(v), 0) for k, v in row.items()}


class TeacherShards:
    def __init__(self, config: BuildConfig, batch_size: int | None):
        self.batching = choose_batch_size(config, batch_size)
        self.step = TeacherStep(self.batching.teacher)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        shards = len(batch["shard"])
        parts = [TeacherBatch(rgb=batch["rgb"][i], K=batch["K"][i], depth=batch["depth"][i] if "depth" in batch else None, valid=batch["valid"][i]) for i in range(shards)]
        t0 = time.perf_counter()
        targets = self.batching.predict(self.step, concat_batches(parts))
        seconds = time.perf_counter() - t0
        rows = [len(p.valid) for p in parts]
        split = np.split(targets, np.cumsum(rows)[:-1])
        out = {k: v for k, v in batch.items() if k != "depth"}  # depth was the teacher's input only
        out["targets"] = _column(split)
        out["teacher_s"] = np.array([seconds * r / sum(rows) for r in rows])
        return out


class WriteShards:
    def __init__(self, config: BuildConfig):
        one_core_per_process()
        self.write = WriteStep(config)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        done = []
        for i in range(len(batch["shard"])):
            times = StageTimes(read=float(batch["read_s"][i]), convert=float(batch["convert_s"][i]), teacher=float(batch["teacher_s"][i]))
            rows = FrameBatch(batch["index"][i], batch["episode_index"][i], batch["frame_index"][i], cameras={})
            frames = ConvertedBatch(rgb=batch["rgb"][i], depth=None, K=batch["K"][i], c2w=batch["c2w"][i])
            done.append(self.write(ShardFrames(int(batch["shard"][i]), rows, frames, times), batch["targets"][i]))
        return {"shard": batch["shard"], "read_s": np.array([t.read for t in done]), "convert_s": np.array([t.convert for t in done]),
                "teacher_s": np.array([t.teacher for t in done]), "write_s": np.array([t.write for t in done]), "frames": np.array([t.frames for t in done])}


def _column(arrays: list[np.ndarray]) -> np.ndarray:
    """A batch column of per-shard arrays: stacked when they agree in shape, else ragged."""
    if len({a.shape for a in arrays}) == 1:
        return np.stack(arrays)
    column = np.empty(len(arrays), dtype=object)
    column[:] = arrays
    return column


class RayDataExecutor(RayClusterExecutor):
    """Ray Data's streaming execution over a Ray cluster (without --address, a local instance)."""

    def run_on_ray(self, ray, shards: list[int]) -> StageTimes:
        import ray.data

        context = ray.data.DataContext.get_current()
        context.enable_progress_bars = False
        context.print_on_execution_start = False
        logging.getLogger("ray.data").setLevel(logging.ERROR)  # the build prints its own progress
        resources = ray.cluster_resources()
        cpus = int(resources.get("CPU", 1))
        workers = min(self.workers or cpus, len(shards))
        teachers = gpu_replicas(resources, self.num_gpus_per_worker) if self.num_gpus_per_worker > 0 else 1
        # Logical CPU shares, so the three pools fit beside each other on any cluster size, with half
        # the CPUs left unclaimed: with every CPU claimed by the pools, Ray Data's resource manager
        # held the readers back for a minute at a time on a 2-CPU machine (measured).
        share = max(0.01, cpus / (2 * (2 * workers + teachers)))
        gpus = self.num_gpus_per_worker or None
        # The teacher is asked once, where it runs, whether the readers decode depth and its batch size.
        needs_depth, batch_size = ray.get(ray.remote(_teacher_needs).options(num_cpus=share, num_gpus=gpus).remote(self.config, self.batch_size))
        shards_per_call = max(1, batch_size // (self.config.shard_size * len(self.config.profile.cameras)))
        ds = ray.data.from_items([{"shard": s} for s in shards], override_num_blocks=len(shards))
        ds = ds.map_batches(ReadShards, fn_constructor_args=(self.config, needs_depth), batch_size=1, compute=ray.data.ActorPoolStrategy(size=workers), num_cpus=share)
        ds = ds.map_batches(TeacherShards, fn_constructor_args=(self.config, batch_size), batch_size=shards_per_call, compute=ray.data.ActorPoolStrategy(size=teachers),
                            num_cpus=share, num_gpus=gpus)
        ds = ds.map_batches(WriteShards, fn_constructor_args=(self.config,), batch_size=1, compute=ray.data.ActorPoolStrategy(size=workers), num_cpus=share)
        times = StageTimes()
        bar = tqdm(total=shard_rows(self.cache, shards), unit="frame", desc=f"build (ray data, {workers} workers)", disable=not self.progress)
        try:
            for row in ds.iter_rows():
                shard_times = StageTimes(read=row["read_s"], convert=row["convert_s"], teacher=row["teacher_s"], write=row["write_s"], frames=int(row["frames"]))
                times.add(shard_times)
                bar.update(shard_times.frames)
        finally:
            bar.close()
        return times


def _teacher_needs(config: BuildConfig, batch_size: int | None) -> tuple[bool, int]:
    """(whether the teacher needs depth, its batch size for the device), run on the teacher's resources."""
    batching = choose_batch_size(config, batch_size)
    if batching.probed:
        print(batching.announcement, flush=True)
    return bool(batching.teacher.needs_depth), batching.size


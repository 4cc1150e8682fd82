"""Ray actor-pool executor: the steps of pipeline/steps.py, each shard's three in one Ray actor.

The hand-made pool that Ray Data's streaming execution (pipeline/executors/ray_data.py, the
`--executor ray` path) replaced; kept as `ray-actors` for benchmarks/bench_ray.py's comparison.

One actor holds one teacher replica (one per GPU, or one per CPU without GPUs), with its batch size
chosen for its device as the local executor's teacher process does. Shards are handed
out dynamically: each actor gets the next shard when it returns one. An actor whose process dies is
restarted by Ray and the shard it was running is retried (shard writes are idempotent: a retried
shard writes the same bytes). Without --address a local Ray instance is started.
"""

from __future__ import annotations

import sys
import time
from collections import deque

from tqdm import tqdm

from cache_schemas.format import open_cache
from pipeline.build import BuildConfig
from pipeline.executors.base import gpu_replicas, one_core_per_process
from pipeline.executors.ray_cluster import RayClusterExecutor
from pipeline.executors.teacher_batch import choose_batch_size
from pipeline.steps import ReadStep, StageTimes, TeacherStep, WriteStep

MAX_RESTARTS = 3


class _ShardActor:
    def __init__(self, config: BuildConfig, batch_size: int | None):
        one_core_per_process()
        cache = open_cache(config.out, mode="r+", require_complete=False)
        self.read, self.write = ReadStep(config, cache), WriteStep(config, cache)
        self.batching = choose_batch_size(config, batch_size)
        if self.batching.probed:
            print(self.batching.announcement, file=sys.stderr, flush=True)
        self.teacher = TeacherStep(self.batching.teacher)

    def ready(self) -> bool:
        return True

    def run(self, shard: int) -> tuple[int, StageTimes]:
        item = self.read(shard, self.batching.teacher.needs_depth)
        t0 = time.perf_counter()
        targets = self.batching.predict(self.teacher, item.teacher_batch())
        item.times.teacher += time.perf_counter() - t0
        return shard, self.write(item, targets)


class RayExecutor(RayClusterExecutor):
    """A pool of Ray actors, each running whole shards (without --address, a local Ray instance)."""

    def run_on_ray(self, ray, shards: list[int]) -> StageTimes:
        return run_with_actors(ray, self.config, shards, self.workers, self.num_gpus_per_worker, self.progress, self.batch_size)


def _num_workers(ray, workers: int | None, num_gpus_per_worker: float) -> int:
    if workers:
        return workers
    resources = ray.cluster_resources()
    if num_gpus_per_worker > 0:
        return gpu_replicas(resources, num_gpus_per_worker)
    return max(1, int(resources.get("CPU", 1)))


def run_with_actors(ray, config: BuildConfig, shards: list[int], workers: int | None, num_gpus_per_worker: float, progress: bool, batch_size: int | None = None) -> StageTimes:
    times = StageTimes()
    if not shards:
        return times
    n = min(_num_workers(ray, workers, num_gpus_per_worker), len(shards))
    actor_cls = ray.remote(num_cpus=1, num_gpus=num_gpus_per_worker, max_restarts=MAX_RESTARTS, max_task_retries=MAX_RESTARTS)(_ShardActor)
    t0 = time.perf_counter()
    actors = [actor_cls.remote(config, batch_size) for _ in range(n)]
    # Start-up (each actor opens the dataset and builds its teacher) is timed apart from the shards.
    ray.get([actor.ready.remote() for actor in actors])
    times.extra["startup_s"] = time.perf_counter() - t0
    queue = deque(shards)
    in_flight = {}
    for actor in actors:
        if queue:
            in_flight[actor.run.remote(queue.popleft())] = actor
    bar = tqdm(total=len(shards), unit="shard", desc=f"build (ray, {n} workers)", disable=not progress)
    try:
        while in_flight:
            [ref], _ = ray.wait(list(in_flight), num_returns=1)
            actor = in_flight.pop(ref)
            _, shard_times = ray.get(ref)  # a shard's user error is unwrapped by RayClusterExecutor.run
            times.add(shard_times)
            bar.update(1)
            if queue:
                in_flight[actor.run.remote(queue.popleft())] = actor
    finally:
        bar.close()
        for actor in actors:
            ray.kill(actor)
    times.extra["shards_s"] = time.perf_counter() - t0 - times.extra["startup_s"]
    return times

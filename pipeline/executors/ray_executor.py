"""Ray executor: the same shard function as the local executor, run by a pool of Ray actors.

One actor holds one teacher replica (one per GPU, or one per CPU without GPUs). Shards are handed
out dynamically: each actor gets the next shard when it returns one. An actor whose process dies is
restarted by Ray and the shard it was running is retried (shard writes are idempotent: a retried
shard writes the same bytes). Without --address a local Ray instance is started.
"""

from __future__ import annotations

import os
import time
from collections import deque

from tqdm import tqdm

from cache_schemas.errors import G3VLAError
from cache_schemas.format import Cache
from pipeline.build import BuildConfig, ShardWorker, StageTimes

MAX_RESTARTS = 3


class _ShardActor:
    def __init__(self, config: BuildConfig):
        os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core per actor; torch would take all
        self.worker = ShardWorker(config)

    def ready(self) -> bool:
        return True

    def run(self, shard: int) -> tuple[int, StageTimes]:
        return shard, self.worker.run(shard)


def run_ray(
    config: BuildConfig,
    cache: Cache,
    shards: list[int],
    address: str | None = None,
    workers: int | None = None,
    num_gpus_per_worker: float = 0.0,
    progress: bool = True,
) -> StageTimes:
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        return run_with_actors(ray, config, cache, shards, workers, num_gpus_per_worker, progress)
    finally:
        if started_here:
            ray.shutdown()


def _num_workers(ray, workers: int | None, num_gpus_per_worker: float) -> int:
    if workers:
        return workers
    resources = ray.cluster_resources()
    if num_gpus_per_worker > 0:
        return max(1, int(resources.get("GPU", 0) / num_gpus_per_worker))
    return max(1, int(resources.get("CPU", 1)))


def run_with_actors(ray, config: BuildConfig, cache: Cache, shards: list[int], workers: int | None, num_gpus_per_worker: float, progress: bool) -> StageTimes:
    times = StageTimes()
    if not shards:
        return times
    n = min(_num_workers(ray, workers, num_gpus_per_worker), len(shards))
    actor_cls = ray.remote(num_cpus=1, num_gpus=num_gpus_per_worker, max_restarts=MAX_RESTARTS, max_task_retries=MAX_RESTARTS)(_ShardActor)
    t0 = time.perf_counter()
    actors = [actor_cls.remote(config) for _ in range(n)]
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
            try:
                _, shard_times = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:
                # A shard's own error (bad input) is not retried: surface it as the user error it is.
                raise exc.cause if isinstance(exc.cause, G3VLAError) else exc from None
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

"""Local executor: one process; the next shard is decoded in a thread while this one is converted,
run through the teacher and written (video decoding releases the GIL)."""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor

from tqdm import tqdm

from pipeline.build import BuildConfig, ShardWorker, StageTimes
from cache_schemas.format import Cache


def run_local(config: BuildConfig, cache: Cache, shards: list[int], progress: bool = True) -> StageTimes:
    worker = ShardWorker(config, cache)
    times = StageTimes()
    if not shards:
        return times
    bar = tqdm(total=sum(_len(cache, s) for s in shards), unit="frame", desc="build", disable=not progress)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="decode") as pool:
        pending: Future = pool.submit(_timed_read, worker, shards[0])
        for k, shard in enumerate(shards):
            batch, read_s = pending.result()
            if k + 1 < len(shards):
                pending = pool.submit(_timed_read, worker, shards[k + 1])
            times.read += read_s
            worker.finish(shard, batch, times)
            bar.update(len(batch.index))
    bar.close()
    return times


def _timed_read(worker: ShardWorker, shard: int):
    t0 = time.perf_counter()
    batch = worker.read(shard)
    return batch, time.perf_counter() - t0


def _len(cache: Cache, shard: int) -> int:
    start, stop = cache.shard_bounds(shard)
    return stop - start

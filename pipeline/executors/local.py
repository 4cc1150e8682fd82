"""Local executor: one process, three stages in three threads, one shard apart.

While shard k is converted and run through the teacher, shard k + 1 is decoded and shard k - 1 is
compressed and written (video decoding, blosc compression and torch kernels release the GIL).
Each queue holds one shard, so memory stays at about three shards whatever the dataset's size.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

from tqdm import tqdm

from cache_schemas.format import Cache
from pipeline.build import ShardWorker, StageTimes


def run_local(worker: ShardWorker, shards: list[int], progress: bool = True) -> StageTimes:
    cache = worker.cache
    times = StageTimes()
    if not shards:
        return times
    bar = tqdm(total=sum(_len(cache, s) for s in shards), unit="frame", desc="build", disable=not progress)
    with ThreadPoolExecutor(1, thread_name_prefix="decode") as reader, ThreadPoolExecutor(1, thread_name_prefix="write") as writer:
        next_batch: Future = reader.submit(worker.read, shards[0], times)
        last_write: Future | None = None
        last_frames = 0
        for k, shard in enumerate(shards):
            batch = next_batch.result()
            if k + 1 < len(shards):
                next_batch = reader.submit(worker.read, shards[k + 1], times)
            frames, targets = worker.compute(batch, times)
            if last_write is not None:
                last_write.result()  # re-raises a failed write; keeps at most one shard queued
                bar.update(last_frames)
            last_write = writer.submit(worker.write, shard, batch, frames, targets, times)
            last_frames = len(batch.index)
        last_write.result()
        bar.update(last_frames)
    bar.close()
    return times


def _len(cache: Cache, shard: int) -> int:
    start, stop = cache.shard_bounds(shard)
    return stop - start

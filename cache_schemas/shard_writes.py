"""The shard-writing protocol of the cache format: every writer (the build, `align`) uses this.

Shards are disjoint objects in every array, so writers of different shards never touch the same
file, and zarr replaces each object atomically (temp file + rename). The done mark is written only
after the shard's objects are fsynced: a shard marked done is always a shard fully written.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cache_schemas.format import Cache


def write_shard_arrays(cache: Cache, shard: int, values: dict[str, np.ndarray]) -> None:
    """The writer's protocol: write every array of the shard, make it durable, then mark it done."""
    start, stop = cache.shard_bounds(shard)
    for name, value in values.items():
        cache.array(name)[start:stop] = value
    for name in values:
        _fsync_shard_object(cache, name, shard)
    cache.array("shard_done")[shard] = 1
    _fsync_shard_object(cache, "shard_done", shard)


def _fsync_shard_object(cache: Cache, name: str, shard: int) -> None:
    arr = cache.array(name)
    key = arr.metadata.encode_chunk_key((shard,) + (0,) * (arr.ndim - 1))
    path = Path(cache.path) / name / key
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)

"""The shard-writing protocol of the cache format: every writer (the build, `align`) uses this.

Shards are disjoint objects in every array, so writers of different shards never touch the same
file, and zarr replaces each object atomically (temp file + rename). The done mark is written only
after the shard's objects and their checksums (cache_schemas/checksums.py) are fsynced: a shard
marked done is always a shard fully written.

A full disk is one line naming the shard, the cache, the space the rest of the cache needs and the
space free; after its first shard, a writer stops when the free space is clearly below what the
unfinished shards will take (estimated from that shard), instead of running into the full disk.
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

import numpy as np

from cache_schemas.checksums import CHECKSUMS, SEALS, columns, record_checksums
from cache_schemas.errors import CacheError
from cache_schemas.format import Cache

DONE = "shard_done"
# Stop after the first shard when the free space is below this fraction of the estimated need: the
# estimate comes from one shard, and a build that only just does not fit meets the full-disk error.
CLEARLY_SHORT = 0.8


def write_shard_arrays(cache: Cache, shard: int, values: dict[str, np.ndarray]) -> None:
    """The writer's protocol: write every array of the shard, record its checksums, make it all
    durable, then mark it done."""
    if sorted(values) != sorted(columns(cache)):
        raise CacheError(f"shard {shard}: a writer must write every array of a shard ({sorted(columns(cache))}), got {sorted(values)}")
    start, stop = cache.shard_bounds(shard)
    try:
        for name, value in values.items():
            cache.array(name)[start:stop] = value
        for name in values:
            _fsync_shard_object(cache, name, shard)
        _record_checksums(cache, shard)
        cache.array(DONE)[shard] = 1
        _fsync_shard_object(cache, DONE, shard)
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise CacheError(
                f"disk full: shard {shard} of cache {cache.path} could not be written; {_space_line(cache)}; "
                "free space and rerun the build to resume"
            ) from None
        raise
    if not cache.space_checked:
        cache.space_checked = True
        _check_room_for_the_rest(cache, shard)


def _record_checksums(cache: Cache, shard: int) -> None:
    record_checksums(cache, shard)
    _fsync_shard_object(cache, CHECKSUMS, shard)
    if cache.has_seals:
        _fsync_shard_object(cache, SEALS, shard)


def clear_shards(cache: Cache, shards: list[int]) -> None:
    """Un-mark shards done (durably, first), then delete their objects, so the next build rebuilds
    them from nothing."""
    for shard in shards:
        cache.array(DONE)[shard] = 0
        _fsync_shard_object(cache, DONE, shard)
        for name in [*columns(cache), CHECKSUMS, *([SEALS] if cache.has_seals else [])]:
            _shard_object(cache, name, shard).unlink(missing_ok=True)


def shard_nbytes(cache: Cache, shard: int) -> int:
    """Bytes shard `shard` takes on disk, over every array."""
    return sum(p.stat().st_size for p in (_shard_object(cache, n, shard) for n in [*columns(cache), CHECKSUMS, DONE]) if p.is_file())


def _check_room_for_the_rest(cache: Cache, shard: int) -> None:
    left = int((~cache.done_mask()).sum())
    need, free = shard_nbytes(cache, shard) * left, shutil.disk_usage(cache.path).free
    if free < CLEARLY_SHORT * need:
        raise CacheError(
            f"not enough disk space for cache {cache.path}: its {left} unfinished shards need about {_mb(need)} "
            f"(estimated from shard {shard}), {_mb(free)} free; free space or build elsewhere, then rerun the build to resume"
        )


def _space_line(cache: Cache) -> str:
    done = cache.done_mask()
    free = _mb(shutil.disk_usage(cache.path).free)
    if not done.any():
        return f"{free} free, less than one shard takes"
    per_shard = shard_nbytes(cache, int(np.flatnonzero(done)[0]))
    return f"the {int((~done).sum())} unfinished shards need about {_mb(per_shard * int((~done).sum()))}, {free} free"


def _mb(nbytes: int) -> str:
    return f"{nbytes / 1e6:.1f} MB"


def _shard_object(cache: Cache, name: str, shard: int) -> Path:
    arr = cache.array(name)
    return Path(cache.path) / name / arr.metadata.encode_chunk_key((shard,) + (0,) * (arr.ndim - 1))


def _fsync_shard_object(cache: Cache, name: str, shard: int) -> None:
    fd = os.open(_shard_object(cache, name, shard), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)

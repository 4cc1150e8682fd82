"""Pipeline step: a shard's converted frames and targets become the cache's arrays, written with the
cache's shard-writing protocol (cache_schemas/shard_writes.py: data, fsync, then the done mark)."""

from __future__ import annotations

import numpy as np
import torch

from cache_schemas.errors import CacheError
from cache_schemas.format import Cache
from cache_schemas.shard_writes import write_shard_arrays
from pipeline.record import ShardRecord


def write_shard(cache: Cache, record: ShardRecord) -> None:
    """Write a whole shard's record (frames and targets) and mark the shard done."""
    shard, (start, stop) = record.shard, cache.shard_bounds(record.shard)
    if not np.array_equal(record.index, np.arange(start, stop)):
        raise CacheError(f"shard {shard}: frames {record.index[:1]}..{record.index[-1:]} do not match rows {start}..{stop - 1}")
    if not np.all(np.isfinite(record.targets)):
        raise CacheError(f"shard {shard}: the teacher produced non-finite targets")
    values = {
        "targets": to_float16(record.targets),
        "K": record.K.astype(np.float32),
        "c2w": record.c2w.astype(np.float32),
        "valid": record.valid,
        "episode_index": record.episode_index,
        "frame_index": record.frame_index,
    }
    if cache.attrs["has_rgb"]:
        values["rgb"] = np.ascontiguousarray(record.rgb.transpose(0, 1, 4, 2, 3))
    write_shard_arrays(cache, shard, values)


def to_float16(x: np.ndarray) -> np.ndarray:
    """float32 -> float16, rounding to nearest even exactly as numpy does, but through torch's
    vectorised kernel: numpy's cast cost 2.8 ms a frame here, a third of the whole write."""
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).to(torch.float16).numpy()

"""Pipeline step: write one whole shard, make it durable, then mark it done.

Shards are disjoint objects in every array, so writers of different shards never touch the same
file, and zarr replaces each object atomically (temp file + rename). The done mark is written only
after the shard's objects are fsynced: a shard marked done is always a shard fully written.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from cache_schemas.errors import CacheError
from cache_schemas.format import Cache
from pipeline.convert import ConvertedBatch
from pipeline.sources.lerobot_source import FrameBatch


def write_shard(cache: Cache, shard: int, batch: FrameBatch, frames: ConvertedBatch, targets: np.ndarray) -> None:
    start, stop = cache.shard_bounds(shard)
    if not np.array_equal(batch.index, np.arange(start, stop)):
        raise CacheError(f"shard {shard}: frames {batch.index[:1]}..{batch.index[-1:]} do not match rows {start}..{stop - 1}")
    if not np.all(np.isfinite(targets)):
        raise CacheError(f"shard {shard}: the teacher produced non-finite targets")
    values = {
        "targets": to_float16(targets),
        "K": frames.K.astype(np.float32),
        "c2w": frames.c2w.astype(np.float32),
        "valid": frames.valid,
        "episode_index": batch.episode_index,
        "frame_index": batch.frame_index,
    }
    if cache.attrs["has_rgb"]:
        values["rgb"] = np.ascontiguousarray(frames.rgb.transpose(0, 1, 4, 2, 3))
    write_shard_arrays(cache, shard, values)


def to_float16(x: np.ndarray) -> np.ndarray:
    """float32 -> float16, rounding to nearest even exactly as numpy does, but through torch's
    vectorised kernel: numpy's cast cost 2.8 ms a frame here, a third of the whole write."""
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).to(torch.float16).numpy()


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

"""Pipeline step: a shard's converted frames and targets become the cache's arrays, written with the
cache's shard-writing protocol (cache_schemas/shard_writes.py: data, fsync, then the done mark)."""

from __future__ import annotations

import numpy as np
import torch

from cache_schemas.errors import CacheError
from cache_schemas.format import CHANNELS, Cache, non_finite_float16
from cache_schemas.shard_writes import write_shard_arrays
from pipeline.record import ShardRecord


def write_shard(cache: Cache, record: ShardRecord) -> None:
    """Write a whole shard's record (frames and targets) and mark the shard done."""
    shard, (start, stop) = record.shard, cache.shard_bounds(record.shard)
    if not np.array_equal(record.index, np.arange(start, stop)):
        raise CacheError(f"shard {shard}: frames {record.index[:1]}..{record.index[-1:]} do not match rows {start}..{stop - 1}")
    targets = to_float16(record.targets)
    check_finite_targets(cache, record, targets)
    values = {
        "targets": targets,
        "K": record.K.astype(np.float32),
        "c2w": record.c2w.astype(np.float32),
        "valid": record.valid,
        "episode_index": record.episode_index,
        "frame_index": record.frame_index,
    }
    if cache.attrs["has_rgb"]:
        values["rgb"] = np.ascontiguousarray(record.rgb.transpose(0, 1, 4, 2, 3))
    write_shard_arrays(cache, shard, values)


def check_finite_targets(cache: Cache, record: ShardRecord, targets: np.ndarray) -> None:
    """Every target as stored (float16) is finite, or nothing of the shard is written: a NaN, or a
    value past float16's 65504 (rays of a focal length near 0), is the teacher's or the
    calibration's error, never data; verify would call it damage and a repair would remake it."""
    bad = non_finite_float16(targets)
    if not bad.any():
        return
    row, view, channel = (int(i[0]) for i in np.nonzero(bad.any(axis=(3, 4))))
    value = float(record.targets[row, view, channel][bad[row, view, channel]][0])
    raise CacheError(
        f"dataset row {int(record.index[row])}, camera '{cache.cameras[view]}': the teacher's {CHANNELS[channel]} target is not finite "
        f"in float16, which the cache stores (a value {value:.3g}); shard {record.shard} not written"
    )


def to_float16(x: np.ndarray) -> np.ndarray:
    """float32 -> float16, rounding to nearest even exactly as numpy does, but through torch's
    vectorised kernel: numpy's cast cost 2.8 ms a frame here, a third of the whole write."""
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).to(torch.float16).numpy()

"""The shard-writing protocol (cache_schemas/shard_writes.py): a shard is marked done only after all
its data is written and durable. Failures are made real (the data write or the fsync raises for one
shard), so nothing depends on when a kill lands."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest
import zarr

from cache_schemas.format import RESOLUTION, create_cache, open_cache
from cache_schemas.shard_writes import write_shard_arrays

SHARD_SIZE = 2


@pytest.fixture
def cache_path(tmp_path) -> Path:
    """An empty cache of 5 frames, one camera, shards of 2 (the last one partial)."""
    path = tmp_path / "cache"
    create_cache(path, num_frames=5, cameras=["front"], shard_size=SHARD_SIZE, with_rgb=False, attrs={})
    return path


def shard_values(shard: int, n: int) -> dict[str, np.ndarray]:
    """Distinct, non-zero contents for every array of a shard of n frames."""
    rng = np.random.default_rng(shard)
    return {
        "targets": rng.normal(size=(n, 1, 4, RESOLUTION, RESOLUTION)).astype(np.float16),
        "K": np.tile(np.array([[100.0, 0, 112], [0, 100, 112], [0, 0, 1]], np.float32), (n, 1, 1, 1)) + shard,
        "c2w": np.tile(np.eye(4, dtype=np.float32), (n, 1, 1, 1)),
        "valid": np.ones((n, 1), bool),
        "episode_index": np.full(n, 7, np.int64),
        "frame_index": np.arange(n, dtype=np.int64) + shard * SHARD_SIZE,
    }


def write(path: Path, shard: int, values: dict | None = None) -> None:
    cache = open_cache(path, mode="r+", require_complete=False)
    start, stop = cache.shard_bounds(shard)
    write_shard_arrays(cache, shard, values if values is not None else shard_values(shard, stop - start))


def done(path: Path) -> list[bool]:
    return open_cache(path, require_complete=False).done_mask().tolist()


def shard_object(path: Path, name: str, shard: int) -> str:
    """The file of array `name`'s shard `shard` (what the protocol fsyncs)."""
    arr = zarr.open_array(zarr.storage.LocalStore(path / name), mode="r")
    return str(path / name / arr.metadata.encode_chunk_key((shard,) + (0,) * (arr.ndim - 1)))


def failing_fsync(monkeypatch, path_to_fail: str) -> None:
    """os.fsync raises EIO for one file, as a failing disk would."""
    real = os.fsync

    def fsync(fd: int) -> None:
        if os.readlink(f"/proc/self/fd/{fd}") == path_to_fail:
            raise OSError(errno.EIO, "injected I/O error", path_to_fail)
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)


def test_a_written_shard_is_done_and_holds_its_data(cache_path):
    write(cache_path, 2)  # the partial last shard (one frame)
    assert done(cache_path) == [False, False, True]
    cache = open_cache(cache_path, require_complete=False)
    for name, value in shard_values(2, 1).items():
        np.testing.assert_array_equal(cache.array(name)[4:5], value, err_msg=name)


@pytest.mark.parametrize("array", ["targets", "frame_index"])
def test_a_shard_whose_data_fsync_fails_is_not_done(cache_path, monkeypatch, array):
    write(cache_path, 0)
    failing_fsync(monkeypatch, shard_object(cache_path, array, 1))
    with pytest.raises(OSError, match="injected"):
        write(cache_path, 1)
    assert done(cache_path) == [True, False, False]
    write(cache_path, 2)  # other shards are unaffected
    assert done(cache_path) == [True, False, True]


def test_a_shard_whose_data_write_fails_is_not_done(cache_path):
    """A directory where one array's shard object should go: that write fails after the arrays
    before it were written (a real failure even for root, whom file modes do not stop)."""
    os.makedirs(shard_object(cache_path, "valid", 1))
    with pytest.raises(OSError):
        write(cache_path, 1)
    assert done(cache_path) == [False, False, False]


def test_every_data_object_is_durable_before_the_done_mark_is_written(cache_path, monkeypatch):
    """Each fsync of a data object happens while the shard is still not done on disk, and the done
    mark's own object is the last one made durable."""
    real = os.fsync
    seen: list[tuple[str, bool]] = []

    def fsync(fd: int) -> None:
        seen.append((os.readlink(f"/proc/self/fd/{fd}"), done(cache_path)[1]))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    write(cache_path, 1)
    data = {shard_object(cache_path, name, 1) for name in shard_values(1, SHARD_SIZE)}
    assert {p for p, _ in seen} >= data, "not every data object of the shard was fsynced"
    assert all(not was_done for p, was_done in seen if p in data), seen
    assert seen[-1] == (shard_object(cache_path, "shard_done", 1), True)

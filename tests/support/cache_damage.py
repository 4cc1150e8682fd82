"""Ways a shard file of a finished cache gets damaged on a cluster disk (test helper, no tests here)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from cache_schemas.shard_file import ShardLayout, read_index

DAMAGES = ("truncate", "flip_payload", "flip_index", "delete", "foreign")


def shard_path(cache: Path, array: str, shard: int) -> Path:
    return ShardLayout.parse(cache / array).shard_path(shard)


def damage(cache: Path, array: str, shard: int, how: str, other: Path | None = None) -> None:
    """Damage shard `shard` of `array` in place; `foreign` copies in the same shard of `other`."""
    path = shard_path(cache, array, shard)
    data = bytearray(path.read_bytes())
    layout = ShardLayout.parse(cache / array)
    if how == "truncate":  # an interrupted copy
        path.write_bytes(data[: len(data) // 2])
    elif how == "flip_payload":  # bytes flipped inside the last chunk's compressed payload
        index = read_index(layout, lambda off, n: bytes(data[off : off + n]), len(data))
        offset, length = (int(x) for x in index[layout.chunks_in(shard) - 1])
        _flip(data, offset + length // 2, min(64, length // 4))
        path.write_bytes(data)
    elif how == "flip_index":  # bytes flipped inside the shard index at the end of the file
        _flip(data, len(data) - layout.index_nbytes + 2, 4)
        path.write_bytes(data)
    elif how == "delete":
        path.unlink()
    elif how == "foreign":
        shutil.copyfile(shard_path(other, array, shard), path)
    else:
        raise ValueError(how)


def _flip(data: bytearray, start: int, n: int) -> None:
    data[start : start + n] = bytes(np.frombuffer(bytes(data[start : start + n]), np.uint8) ^ 0xFF)

"""The bytes of one shard file of a cache array: its index, its chunks, and their checksums.

Cache format 2 (cache_schemas/format.py) stores every per-frame array with zarr's sharding codec:
one file per shard of S frames; chunks coded `bytes` -> `blosc` -> `crc32c`, so each stored chunk
ends in the crc32c of its compressed bytes (4 bytes, little-endian); the shard index (offset and
length of each chunk, little-endian uint64, 2**64 - 1 for a chunk never written) followed by its
own crc32c at the end of the file. Zarr checks both on every read it makes. This module checks them
for the readers that bypass zarr (the fast row reader, `g3vla-cache verify`, the check of a cache's
small arrays on open) and reads the chunks' checksums back for the cache's checksum table
(cache_schemas/checksums.py).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import google_crc32c  # zarr's own crc32c dependency
import numpy as np

EMPTY = 2**64 - 1
CRC_BYTES = 4
CHUNK_CODECS = ["bytes", "blosc", "crc32c"]
INDEX_CODECS = ["bytes", "crc32c"]


class ShardDamage(Exception):
    """A shard file is not what was written; the message says how (callers name cache, array, shard)."""


@dataclass(frozen=True)
class ShardLayout:
    """Where the chunks of one array live: read from its zarr.json."""

    array_dir: Path
    num_rows: int
    shard_rows: int
    chunk_rows: int
    frame_shape: tuple[int, ...]
    dtype: np.dtype
    fill_value: object
    separator: str

    @classmethod
    def parse(cls, array_dir: Path) -> ShardLayout | None:
        """The layout of the array at `array_dir`, or None when it is not format 2's layout."""
        try:
            meta = json.loads((Path(array_dir) / "zarr.json").read_text())
            (codec,) = meta["codecs"]
            if codec["name"] != "sharding_indexed" or meta["chunk_grid"]["name"] != "regular":
                return None
            conf = codec["configuration"]
            shape, shard = meta["shape"], meta["chunk_grid"]["configuration"]["chunk_shape"]
            inner = conf["chunk_shape"]
            if list(inner[1:]) != list(shape[1:]) or list(shard[1:]) != list(shape[1:]) or shard[0] % inner[0]:
                return None
            if [c["name"] for c in conf["codecs"]] != CHUNK_CODECS or [c["name"] for c in conf["index_codecs"]] != INDEX_CODECS:
                return None
            if conf["codecs"][0].get("configuration", {}).get("endian", "little") != "little" or conf.get("index_location", "end") != "end":
                return None
            if meta["chunk_key_encoding"]["name"] != "default":
                return None
            return cls(
                array_dir=Path(array_dir),
                num_rows=int(shape[0]),
                shard_rows=int(shard[0]),
                chunk_rows=int(inner[0]),
                frame_shape=tuple(int(x) for x in shape[1:]),
                dtype=np.dtype(meta["data_type"]).newbyteorder("<"),
                fill_value=meta.get("fill_value", 0),
                separator=meta["chunk_key_encoding"].get("configuration", {}).get("separator", "/"),
            )
        except (OSError, KeyError, TypeError, ValueError):
            return None

    @property
    def name(self) -> str:
        return self.array_dir.name

    @property
    def chunks_per_shard(self) -> int:
        return self.shard_rows // self.chunk_rows

    @property
    def chunk_nbytes(self) -> int:
        """Decoded bytes of one chunk (zarr stores edge chunks at full size too)."""
        return self.chunk_rows * int(np.prod(self.frame_shape, dtype=np.int64)) * self.dtype.itemsize

    @property
    def index_nbytes(self) -> int:
        return 16 * self.chunks_per_shard + CRC_BYTES

    def shard_path(self, shard: int) -> Path:
        key = self.separator.join(["c", str(shard), *(["0"] * len(self.frame_shape))])
        return self.array_dir / key

    def chunks_in(self, shard: int) -> int:
        """Chunks shard `shard` holds (the last shard of an array may hold fewer)."""
        rows = min(self.shard_rows, self.num_rows - shard * self.shard_rows)
        return -(-rows // self.chunk_rows)


Reader = Callable[[int, int], bytes]  # (offset, length) -> bytes


def read_index(layout: ShardLayout, read: Reader, size: int) -> np.ndarray:
    """The (chunks, 2) offset/length table of a shard file of `size` bytes, checked."""
    n = layout.index_nbytes
    if size < n:
        raise ShardDamage(f"file is {size} bytes, shorter than its {n}-byte index (truncated)")
    raw = read(size - n, n)
    if len(raw) != n or google_crc32c.value(raw[:-CRC_BYTES]) != int.from_bytes(raw[-CRC_BYTES:], "little"):
        raise ShardDamage("shard index checksum mismatch (file truncated or overwritten)")
    index = np.frombuffer(raw[:-CRC_BYTES], dtype="<u8").reshape(-1, 2)
    written = index[:, 0] != EMPTY
    if np.any(index[written, 1] < CRC_BYTES) or np.any(index[written, 0] + index[written, 1] > size - n):
        raise ShardDamage("shard index points outside the file")
    return index


def chunk_range(index: np.ndarray, j: int) -> tuple[int, int] | None:
    offset, length = (int(x) for x in index[j])
    return None if offset == EMPTY and length == EMPTY else (offset, length)


def verified_payload(stored: bytes, expected_crc: int | None) -> memoryview:
    """The compressed bytes of a stored chunk, after checking its crc32c (and, given, that it is
    the checksum this cache recorded for the chunk, which a chunk of another cache would not have)."""
    view = memoryview(stored)
    payload, crc = view[:-CRC_BYTES], int.from_bytes(view[-CRC_BYTES:], "little")
    if google_crc32c.value(payload) != crc:
        raise ShardDamage("chunk checksum mismatch (bytes changed on disk)")
    if expected_crc is not None and crc != expected_crc:
        raise ShardDamage("chunk is not the one this cache wrote (its checksum differs from the cache's checksum table)")
    return payload


def stored_checksums(layout: ShardLayout, shard: int) -> np.ndarray:
    """The crc32c each chunk of a shard file carries, read back from the file (for the table)."""
    fd = os.open(layout.shard_path(shard), os.O_RDONLY)
    try:
        index = read_index(layout, lambda off, n: os.pread(fd, n, off), os.fstat(fd).st_size)
        crcs = np.zeros(layout.chunks_in(shard), dtype=np.uint32)
        for j in range(len(crcs)):
            where = chunk_range(index, j)
            if where is None:
                raise ShardDamage(f"chunk {j} was not written")
            crcs[j] = int.from_bytes(os.pread(fd, CRC_BYTES, where[0] + where[1] - CRC_BYTES), "little")
        return crcs
    finally:
        os.close(fd)


def read_shard_chunks(layout: ShardLayout, shard: int, expected_crcs: np.ndarray | None) -> list[memoryview]:
    """Every chunk's compressed bytes of a shard file read whole, each one checked."""
    try:
        data = layout.shard_path(shard).read_bytes()
    except FileNotFoundError:
        raise ShardDamage("shard file is missing") from None
    index = read_index(layout, lambda off, n: data[off : off + n], len(data))
    chunks = []
    for j in range(layout.chunks_in(shard)):
        where = chunk_range(index, j)
        if where is None:
            raise ShardDamage(f"chunk {j} is missing from the shard index")
        expected = None if expected_crcs is None else int(expected_crcs[j])
        try:
            chunks.append(verified_payload(data[where[0] : where[0] + where[1]], expected))
        except ShardDamage as exc:
            raise ShardDamage(f"chunk {j}: {exc}") from None
    return chunks


def decode_chunk(layout: ShardLayout, payload: memoryview) -> np.ndarray:
    """A checked chunk's rows, (chunk_rows, *frame_shape), checked to decode to the array's shape."""
    import numcodecs.blosc

    try:
        raw = numcodecs.blosc.decompress(payload)
    except RuntimeError as exc:
        raise ShardDamage(f"chunk does not decompress ({exc})") from None
    if len(raw) != layout.chunk_nbytes:
        raise ShardDamage(f"chunk decodes to {len(raw)} bytes, not the {layout.chunk_nbytes} of its shape")
    return np.frombuffer(raw, dtype=layout.dtype).reshape(layout.chunk_rows, *layout.frame_shape)

"""Random rows of the cache's big per-frame arrays (`targets`, `rgb`), read straight from the shard files.

A cache array (cache_schemas/format.py) is sharded by S frames with one frame per inner chunk, coded
`bytes` + `blosc` + `crc32c`, with the shard index (offset, length per chunk; crc32c) at the end of
each shard file (cache_schemas/shard_file.py). Reading one row through zarr costs ~2-5 ms, almost
all per-call overhead; here a row is one `pread` of its chunk, a crc32c check against the chunk's
own checksum and the cache's checksum table (cache_schemas/checksums.py), and one blosc decode into
the output batch. Blosc's own threads are turned off: on a busy 2-core machine they made a decode 4x
slower. A damaged chunk, index or file of a done shard is a `DamagedCacheError` (one line, with the
repair command), never data; rows of a shard not done read as the fill value.

The fast path is taken only for the exact layout above, and only after it has read back row 0 the
same as zarr does; anything else (a zarr change) falls back to zarr's orthogonal indexing, which is
slower and checks only what zarr checks (each chunk's and index's crc32c). Shard indices are cached
per process: a done shard is never rewritten.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import zarr

from cache_schemas.checksums import CHECKSUMS, COLUMNS_ATTR, damaged, layout_of, read_table_shard
from cache_schemas.format import ATTRS_KEY
from cache_schemas.shard_file import ShardDamage, ShardLayout, chunk_range, read_index, verified_payload


class CacheRows:
    """Rows of one cache array by global index: `read(rows)` -> (n, *frame_shape) array."""

    def __init__(self, array_dir: Path):
        self.array_dir = Path(array_dir)
        self.cache_path = self.array_dir.parent
        self.name = self.array_dir.name
        meta = json.loads((self.array_dir / "zarr.json").read_text())
        self.shape = tuple(meta["shape"])
        self.dtype = np.dtype(meta["data_type"])
        self.frame_shape = self.shape[1:]
        self._fill = meta.get("fill_value", 0)
        root = json.loads((self.cache_path / "zarr.json").read_text())
        self._attrs = root["attributes"][ATTRS_KEY]
        self._shard_rows = int(self._attrs["shard_size"])
        self._done = self._open(self.cache_path / "shard_done")[:] == 1
        self._expected = self._checksum_column()
        layout = ShardLayout.parse(self.array_dir)
        self._layout = layout if layout is not None and layout.chunk_rows == 1 else None
        self._indices: dict[int, np.ndarray] = {}
        self._zarr: zarr.Array | None = None
        self._pid = os.getpid()
        import numcodecs.blosc

        numcodecs.blosc.use_threads = False
        if self._layout is not None and not self._agrees_with_zarr():
            self._layout = None

    @property
    def fast(self) -> bool:
        return self._layout is not None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_zarr"] = None
        return state

    def read(self, rows: np.ndarray | list[int], out: np.ndarray | None = None) -> np.ndarray:
        """Rows into `out` ((n, *frame_shape), C-contiguous) or a new array."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size and (rows.min() < 0 or rows.max() >= self.shape[0]):
            raise IndexError(f"rows out of range for an array of {self.shape[0]} frames")
        if out is None:
            out = np.empty((len(rows), *self.frame_shape), dtype=self.dtype)
        if self._layout is None:
            out[...] = self._read_zarr(rows)
            return out
        for k, row in enumerate(rows):
            self._read_fast(int(row), out[k])
        return out

    def _checksum_column(self) -> np.ndarray:
        """The crc32c the cache recorded for each row's chunk of this array, read through zarr
        (which checks the table's own crc32c); when that fails, shard by shard, to name the damage."""
        table = self._open(self.cache_path / CHECKSUMS)
        column = list(table.attrs[COLUMNS_ATTR]).index(self.name)
        try:
            return table[:, column]
        except Exception:  # noqa: BLE001 -- zarr's crc32c check raises ValueError, blosc RuntimeError
            layout = layout_of(self.cache_path, CHECKSUMS)
            for shard in map(int, np.flatnonzero(self._done)):
                read_table_shard(self.cache_path, self._attrs, shard, layout)  # raises naming the shard
            raise

    # -- the fast path ----------------------------------------------------------------------------

    def _read_fast(self, row: int, out: np.ndarray) -> None:
        from numcodecs import Blosc

        shard, j = divmod(row, self._shard_rows)
        if not self._done[shard]:  # rows of a shard not done hold nothing yet
            out[...] = self._fill
            return
        try:
            payload = self._chunk(shard, j, int(self._expected[row]))
        except ShardDamage as exc:
            raise damaged(self.cache_path, self._attrs, self.name, shard, f"row {row}: {exc}") from None
        except OSError as exc:  # an I/O error of the disk itself
            raise damaged(self.cache_path, self._attrs, self.name, shard, f"row {row}: {exc.strerror or exc}") from None
        Blosc().decode(payload, out=out.reshape(-1).view(np.uint8))

    def _chunk(self, shard: int, j: int, expected_crc: int) -> memoryview:
        try:
            fd = os.open(self._layout.shard_path(shard), os.O_RDONLY)
        except FileNotFoundError:
            raise ShardDamage("shard file is missing") from None
        try:
            index = self._indices.get(shard)
            if index is None:
                index = self._indices[shard] = read_index(self._layout, lambda off, n: os.pread(fd, n, off), os.fstat(fd).st_size)
            where = chunk_range(index, j)
            if where is None:
                raise ShardDamage(f"chunk {j} is missing from the shard index")
            stored = os.pread(fd, where[1], where[0])
        finally:
            os.close(fd)
        if len(stored) != where[1]:
            raise ShardDamage("chunk is cut short (file truncated)")
        return verified_payload(stored, expected_crc)

    def _agrees_with_zarr(self) -> bool:
        """Row 0 read both ways; a damaged row 0 is an error here, not a reason to use zarr."""
        mine = np.empty(self.frame_shape, dtype=self.dtype)
        self._read_fast(0, mine)
        try:
            return bool(np.array_equal(mine, self._array()[0], equal_nan=mine.dtype.kind == "f"))
        except Exception:  # noqa: BLE001 -- any surprise in the layout: use zarr
            return False

    # -- the zarr path ----------------------------------------------------------------------------

    def _open(self, path: Path) -> zarr.Array:
        return zarr.open_array(zarr.storage.LocalStore(path, read_only=True), mode="r")

    def _array(self) -> zarr.Array:
        if self._zarr is None or self._pid != os.getpid():
            self._zarr = self._open(self.array_dir)
            self._pid = os.getpid()
        return self._zarr

    def _read_zarr(self, rows: np.ndarray) -> np.ndarray:
        out = np.empty((len(rows), *self.frame_shape), dtype=self.dtype)
        arr = self._array()
        for shard in np.unique(rows // self._shard_rows):
            mine = rows // self._shard_rows == shard
            key = arr.metadata.encode_chunk_key((int(shard),) + (0,) * len(self.frame_shape))
            if self._done[shard] and not (self.array_dir / key).is_file():
                raise damaged(self.cache_path, self._attrs, self.name, int(shard), "shard file is missing")
            unique, inverse = np.unique(rows[mine], return_inverse=True)  # zarr wants sorted, distinct rows
            try:
                out[mine] = arr.oindex[unique][inverse]
            except Exception as exc:  # noqa: BLE001 -- zarr's crc32c check raises ValueError, blosc RuntimeError
                raise damaged(
                    self.cache_path,
                    self._attrs,
                    self.name,
                    int(shard),
                    f"zarr cannot read it ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})",
                ) from None
        return out

"""Random rows of the cache's big per-frame arrays (`targets`, `rgb`), read straight from the shard files.

A cache array (cache_schemas/format.py) is sharded by S frames with one frame per inner chunk, coded
`bytes` + `blosc`, with the shard index (offset, length per chunk; little-endian uint64; crc32c) at
the end of each shard file. Reading one row through zarr costs ~2-5 ms, almost all per-call
overhead; here a row is one `pread` of its chunk and one blosc decode into the output batch.
Blosc's own threads are turned off: on a busy 2-core machine they made a decode 4x slower.

The fast path is taken only for the exact layout above, and only after it has read back row 0 the
same as zarr does; anything else (another codec chain, a zarr change) falls back to zarr's
orthogonal indexing, which is slower but always right. Shard indices are cached per process: a
done shard is never rewritten.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import zarr

_EMPTY = 2**64 - 1


def _fast_layout(meta: dict) -> dict | None:
    """The parameters of the layout this reader decodes itself, or None for any other layout."""
    try:
        (codec,) = meta["codecs"]
        if codec["name"] != "sharding_indexed" or meta["chunk_grid"]["name"] != "regular":
            return None
        conf = codec["configuration"]
        inner = conf["chunk_shape"]
        shard = meta["chunk_grid"]["configuration"]["chunk_shape"]
        shape = meta["shape"]
        names = [c["name"] for c in conf["codecs"]]
        index_names = [c["name"] for c in conf["index_codecs"]]
        if inner[0] != 1 or list(inner[1:]) != list(shape[1:]) or list(shard[1:]) != list(shape[1:]):
            return None
        if names != ["bytes", "blosc"] or conf["codecs"][0].get("configuration", {}).get("endian", "little") != "little":
            return None
        if index_names not in (["bytes", "crc32c"], ["bytes"]) or conf.get("index_location", "end") != "end":
            return None
        if meta["chunk_key_encoding"]["name"] != "default":
            return None
        return {
            "shard_rows": int(shard[0]),
            "frame_shape": tuple(int(x) for x in shape[1:]),
            "dtype": np.dtype(meta["data_type"]).newbyteorder("<"),
            "fill_value": meta.get("fill_value", 0),
            "separator": meta["chunk_key_encoding"].get("configuration", {}).get("separator", "/"),
            "crc": index_names[-1] == "crc32c",
        }
    except (KeyError, TypeError, ValueError):
        return None


class CacheRows:
    """Rows of one cache array by global index: `read(rows)` -> (n, *frame_shape) array."""

    def __init__(self, array_dir: Path):
        self.array_dir = Path(array_dir)
        meta = json.loads((self.array_dir / "zarr.json").read_text())
        self.shape = tuple(meta["shape"])
        self.dtype = np.dtype(meta["data_type"])
        self.frame_shape = self.shape[1:]
        self._layout = _fast_layout(meta)
        self._indices: dict[int, np.ndarray | None] = {}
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

    # -- the fast path ----------------------------------------------------------------------------

    def _shard_file(self, shard: int) -> Path:
        sep = self._layout["separator"]
        key = sep.join(["c", str(shard), *(["0"] * len(self.frame_shape))])
        return self.array_dir / key

    def _shard_index(self, shard: int, fd: int, size: int) -> np.ndarray:
        index = self._indices.get(shard)
        if index is None:
            s = self._layout["shard_rows"]
            n_bytes = 16 * s + (4 if self._layout["crc"] else 0)
            raw = os.pread(fd, n_bytes, size - n_bytes)
            index = np.frombuffer(raw[: 16 * s], dtype="<u8").reshape(s, 2)
            if self._layout["crc"]:
                import google_crc32c  # zarr's own crc32c dependency

                if int.from_bytes(raw[16 * s :], "little") != google_crc32c.value(raw[: 16 * s]):
                    raise OSError(f"{self._shard_file(shard)}: shard index checksum mismatch")
            self._indices[shard] = index
        return index

    def _read_fast(self, row: int, out: np.ndarray) -> None:
        from numcodecs import Blosc

        s = self._layout["shard_rows"]
        shard, j = divmod(row, s)
        path = self._shard_file(shard)
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:  # a shard never written holds the fill value
            out[...] = self._layout["fill_value"]
            return
        try:
            index = self._shard_index(shard, fd, os.fstat(fd).st_size)
            offset, length = (int(x) for x in index[j])
            if offset == _EMPTY and length == _EMPTY:
                out[...] = self._layout["fill_value"]
                return
            raw = os.pread(fd, length, offset)
        finally:
            os.close(fd)
        Blosc().decode(raw, out=out.reshape(-1).view(np.uint8))

    def _agrees_with_zarr(self) -> bool:
        try:
            mine = np.empty(self.frame_shape, dtype=self.dtype)
            self._read_fast(0, mine)
            return bool(np.array_equal(mine, self._array()[0], equal_nan=mine.dtype.kind == "f"))
        except Exception:  # noqa: BLE001 -- any surprise in the layout: use zarr
            return False

    # -- the zarr path ----------------------------------------------------------------------------

    def _array(self) -> zarr.Array:
        if self._zarr is None or self._pid != os.getpid():
            self._zarr = zarr.open_array(zarr.storage.LocalStore(self.array_dir, read_only=True), mode="r")
            self._pid = os.getpid()
        return self._zarr

    def _read_zarr(self, rows: np.ndarray) -> np.ndarray:
        if len(rows) == 0:
            return np.empty((0, *self.frame_shape), dtype=self.dtype)
        unique, inverse = np.unique(rows, return_inverse=True)  # zarr wants sorted, distinct rows
        return self._array().oindex[unique][inverse]

"""Shared-memory slots for the shards in flight between stage processes.

A worker puts a shard's record in one of its slots (`put`: the record codec's large arrays, frames
and depth, go into shared memory, the rest travels as a small message) and the teacher writes the
shard's targets back into the same slot, so the large arrays never go through a pipe: pickling
a shard's float32 targets through a multiprocessing queue cost 2.3 ms of CPU per row on the sending
side alone here, more than compressing them. Only the slot's number and the small arrays travel.

The parent creates every slot before the stage processes start and unlinks them when the build
ends; a worker owns its slots (MAX_IN_FLIGHT of them), which is what bounds its read-ahead.
"""

from __future__ import annotations

from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

from cache_schemas.format import CHANNELS, RESOLUTION
from pipeline.record import LARGE_ARRAYS, ShardRecord


@dataclass(frozen=True)
class SlotLayout:
    rows: int  # the shard size
    views: int
    resolution: int = RESOLUTION

    def shapes(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        n, v, r = self.rows, self.views, self.resolution
        return {
            "rgb": ((n, v, r, r, 3), np.dtype(np.uint8)),
            "depth": ((n, v, r, r), np.dtype(np.float32)),
            "targets": ((n, v, len(CHANNELS), r, r), np.dtype(np.float32)),
        }

    @property
    def nbytes(self) -> int:
        return sum(int(np.prod(shape)) * dtype.itemsize for shape, dtype in self.shapes().values())


class Slots:
    """The slots of one build, created by the parent (`create`) or attached by a child (`attach`)."""

    def __init__(self, layout: SlotLayout, memories: list[shared_memory.SharedMemory], owner: bool):
        self.layout = layout
        self._memories = memories
        self._owner = owner
        self._arrays: list[dict[str, np.ndarray]] | None = None  # made on first use: the parent never maps them

    @classmethod
    def create(cls, layout: SlotLayout, count: int) -> Slots:
        # Pages of /dev/shm are only allocated when touched: an unused depth region costs nothing.
        return cls(layout, [shared_memory.SharedMemory(create=True, size=layout.nbytes) for _ in range(count)], owner=True)

    @classmethod
    def attach(cls, layout: SlotLayout, names: list[str]) -> Slots:
        return cls(layout, [shared_memory.SharedMemory(name=name) for name in names], owner=False)

    @property
    def names(self) -> list[str]:
        return [m.name for m in self._memories]

    def array(self, slot: int, name: str, rows: int) -> np.ndarray:
        """The first `rows` rows of array `name` of slot `slot` (a view into shared memory)."""
        if self._arrays is None:
            self._arrays = [self._views(m) for m in self._memories]
        return self._arrays[slot][name][:rows]

    def put(self, slot: int, record: ShardRecord) -> dict[str, np.ndarray]:
        """The record's large arrays into `slot`; returns the rest of its arrays (the message)."""
        arrays = record.to_arrays()
        for name in LARGE_ARRAYS:
            if name in arrays:
                self.array(slot, name, record.num_rows)[...] = arrays.pop(name)
        return arrays

    def get(self, slot: int, message: dict[str, np.ndarray], with_depth: bool) -> ShardRecord:
        """The record `put` into `slot`: its frames (and depth) views into the slot, its targets
        the slot's targets region, for the teacher to fill."""
        record = ShardRecord.from_arrays(message)
        n = record.num_rows
        record.rgb, record.targets = self.array(slot, "rgb", n), self.array(slot, "targets", n)
        record.depth = self.array(slot, "depth", n) if with_depth else None
        return record

    def close(self) -> None:
        self._arrays = None
        for m in self._memories:
            m.close()
            if self._owner:
                m.unlink()

    def _views(self, memory: shared_memory.SharedMemory) -> dict[str, np.ndarray]:
        views, offset = {}, 0
        for name, (shape, dtype) in self.layout.shapes().items():
            views[name] = np.ndarray(shape, dtype, buffer=memory.buf, offset=offset)
            offset += int(np.prod(shape)) * dtype.itemsize
        return views

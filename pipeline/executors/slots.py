"""Shared-memory slots for the shards in flight between stage processes.

A worker puts a shard's record in one of its slots (`put`: the record codec's large arrays, frames
and depth, go into shared memory, the rest travels as a small message) and the teacher writes the
shard's targets back into the same slot, so the large arrays never go through a pipe: pickling
a shard's float32 targets through a multiprocessing queue cost 2.3 ms of CPU per row on the sending
side alone here, more than compressing them. Only the slot's number and the small arrays travel.

The parent creates every slot before the stage processes start and unlinks them when the build
ends; a worker owns its slots (MAX_IN_FLIGHT of them), which is what bounds its read-ahead. Slots
are named by the cache they build (`slot_prefix`), and so are the semaphores of the build's queues
(`named_semaphores`, which also carry the pid of the process that made them): the next build of that
cache, holding its build lock, unlinks what a SIGKILL of a whole build's process group (Python's
resource tracker with it) left in /dev/shm. Nothing else can have those names.
"""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np
import psutil

from cache_schemas.format import CHANNELS, RESOLUTION
from pipeline.record import LARGE_ARRAYS, ShardRecord

SHARED_MEMORY = "/dev/shm"  # where multiprocessing.shared_memory's slots live on Linux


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
    def create(cls, layout: SlotLayout, count: int, prefix: str | None = None) -> Slots:
        """`count` slots, named `<prefix>-<k>` (after removing any left under that prefix), or
        with names of Python's choosing when no prefix is given."""
        if prefix is not None:
            remove_leftovers(prefix)
        # Pages of /dev/shm are only allocated when touched: an unused depth region costs nothing.
        names = [None if prefix is None else f"{prefix}-{k}" for k in range(count)]
        return cls(layout, [shared_memory.SharedMemory(name=name, create=True, size=layout.nbytes) for name in names], owner=True)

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


def slot_prefix(cache: Path) -> str:
    """The name prefix of the slots of builds of `cache` (short: POSIX shm names are limited)."""
    return "g3vla-" + hashlib.sha256(str(Path(cache).resolve()).encode()).hexdigest()[:16]


@contextmanager
def named_semaphores(prefix: str) -> Iterator[None]:
    """Semaphores made in the block (a queue's locks) are named `<prefix>-sem-<pid>-...`, not
    Python's `mp-...`. multiprocessing keeps that prefix in the process's config ("semprefix"), its
    only handle on the names; it is restored after the block."""
    config = mp.current_process()._config
    previous = config.get("semprefix")
    config["semprefix"] = f"/{prefix}-sem-{os.getpid()}"
    try:
        yield
    finally:
        config["semprefix"] = previous


def remove_leftovers(prefix: str) -> list[str]:
    """Unlink the slots (`<prefix>-<k>`) and semaphores (`sem.<prefix>-sem-<pid>-...`, as glibc
    names them in /dev/shm) that a killed build left; returns their names. The semaphores of a live
    process are kept: a build that failed in this process may still hold its queues, and Python
    unlinks their semaphores when it collects them (it warns if they are gone by then)."""
    removed = []
    for path in sorted(Path(SHARED_MEMORY).glob(f"{prefix}-*")):
        try:
            stale = shared_memory.SharedMemory(name=path.name)
        except FileNotFoundError:
            continue
        stale.close()
        stale.unlink()
        removed.append(path.name)
    for path in sorted(Path(SHARED_MEMORY).glob(f"sem.{prefix}-sem-*")):
        if _maker_is_alive(path.name.removeprefix(f"sem.{prefix}-sem-")):
            continue
        try:
            os.unlink(path)
        except FileNotFoundError:
            continue
        removed.append(path.name)
    return removed


def _maker_is_alive(suffix: str) -> bool:
    """Whether the process whose pid starts `suffix` (`<pid>-<n>`) is running."""
    pid = suffix.split("-", 1)[0]
    # Not a pid: named before semaphores carried their maker's pid.
    return pid.isdigit() and psutil.pid_exists(int(pid))

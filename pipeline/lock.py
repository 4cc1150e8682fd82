"""One build at a time per cache: a second build on the same cache is refused, not interleaved.

An advisory `flock` on a file inside the cache folder; the kernel drops it when the holder dies, so
a SIGKILLed build never leaves a stale lock behind.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from cache_schemas.errors import CacheError
from cache_schemas.format import LOCK_FILE


@contextmanager
def build_lock(cache_path: Path) -> Iterator[None]:
    fd = os.open(Path(cache_path) / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise CacheError(f"another build is running on {cache_path}; wait for it or use another output path") from None
        _remove_stale_partials(Path(cache_path))
        yield
    finally:
        os.close(fd)


def _remove_stale_partials(cache_path: Path) -> None:
    """Temp files of a killed writer (zarr writes `<key>.<uuid>.partial`, then renames). Only the
    lock holder writes, so any left now are dead."""
    for path in cache_path.rglob("*.partial"):
        path.unlink(missing_ok=True)

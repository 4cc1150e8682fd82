"""One build at a time per cache, from before the cache exists: concurrent first builds into one
`--out` never race to create it, and a second build is refused, not interleaved.

Creation is serialised by a short blocking `flock` on the parent folder: under it, what a failed
creation left (staging folders, a skeleton of an older version that no shard was written to) is
removed, the cache is created if there is none, and the build lock inside it (a non-blocking
`flock` on its lock file) is taken or refused. The kernel drops both locks when their holder dies,
so a SIGKILLed build never leaves a stale lock behind.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from cache_schemas.errors import CacheError
from cache_schemas.format import LOCK_FILE, STAGING_SUFFIX, is_failed_skeleton


@contextmanager
def build_lock(out: Path, create: Callable[[], None]) -> Iterator[None]:
    """Hold the build lock of the cache at `out` for the block; `create` makes the cache first when
    there is none. CacheError (one line) when another build holds it or the folder is not writable."""
    out = Path(out)
    if out.is_file():
        raise CacheError(f"output path {out} is a file; give a folder path for the cache")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with _folder_lock(out.parent):
            _remove_failed_creations(out)
            if not out.exists():
                create()
            fd = _try_lock(out)
    except OSError as exc:  # a read-only or foreign folder
        raise CacheError(f"cannot create or lock the cache at {out}: {exc.strerror or exc}") from None
    try:
        _remove_stale_partials(out)
        yield
    finally:
        os.close(fd)


@contextmanager
def _folder_lock(folder: Path) -> Iterator[None]:
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # blocking: held only while a cache is created
        yield
    finally:
        os.close(fd)


def _try_lock(out: Path) -> int:
    fd = os.open(out / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise CacheError(f"another build is running on {out}; wait for it or use another output path") from None
    return fd


def _remove_failed_creations(out: Path) -> None:
    """Creations happen only under the folder lock, so staging folders found now are dead; so is a
    skeleton that lacks arrays and has no shard done (left by older versions, which staged in place)."""
    for staging in out.parent.glob(f"{out.name}{STAGING_SUFFIX}*"):
        shutil.rmtree(staging, ignore_errors=True)
    if is_failed_skeleton(out):
        print(f"removing {out}: the skeleton of a cache whose creation failed (no shard was written)", file=sys.stderr)
        shutil.rmtree(out)


def _remove_stale_partials(cache_path: Path) -> None:
    """Temp files of a killed writer (zarr writes `<key>.<uuid>.partial`, then renames). Only the
    lock holder writes, so any left now are dead."""
    for path in cache_path.rglob("*.partial"):
        path.unlink(missing_ok=True)

"""Stop zarr's IO thread at exit before zarr's own atexit cleanup does.

zarr (3.x, `zarr.core.sync.cleanup_resources`) asks its event-loop thread to stop, waits 0.2 s for
it, then closes the loop whether or not it stopped. On a loaded machine the thread is not scheduled
in time, `loop.close()` raises "Cannot close a running event loop", and every process that touched
a cache (a build refused with one line, say) ends its output with a traceback. Waiting here, before
zarr's handler runs (cache_schemas/format.py registers this one after zarr's), lets that handler
find a stopped loop and close it cleanly.
"""

from __future__ import annotations

from zarr.core import sync

PATIENCE_S = 30.0  # a wedged loop must not hang the exit for ever


def stop_zarr_io_thread(patience_s: float = PATIENCE_S) -> None:
    loop, thread = sync.loop[0], sync.iothread[0]
    if loop is None or thread is None or loop.is_closed():
        return
    loop.call_soon_threadsafe(loop.stop)
    thread.join(patience_s)

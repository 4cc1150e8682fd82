"""The Ray instance a run uses: join the one that is running or the cluster at `address`, else
start a local one; stop only what was started here, so a caller's own instance is left alone."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


@contextmanager
def ray_session(address: str | None = None, log_to_driver: bool = False) -> Iterator[Any]:
    """`log_to_driver`: show the workers' output here (a training run's progress bar)."""
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=log_to_driver, configure_logging=False)
    try:
        yield ray
    finally:
        if started_here:
            ray.shutdown()

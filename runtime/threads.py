"""Thread counts of worker processes."""

from __future__ import annotations

import os


def one_core_per_process() -> None:
    """A CPU worker (process or Ray actor) gets one core: lerobot's decoder makes small torch copies
    per frame, and torch's intra-op pool on every core made them contend with the other workers
    (measured about 30x slower)."""
    import torch

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)

"""Frames spread evenly over a cache, for statistics that need not read every frame."""

from __future__ import annotations

import numpy as np


def spread_rows(rows: np.ndarray, max_frames: int | None) -> np.ndarray:
    """At most `max_frames` of `rows`, evenly spaced, first and last included; all when None."""
    if max_frames is None or len(rows) <= max_frames:
        return rows
    return rows[np.unique(np.linspace(0, len(rows) - 1, max_frames).round().astype(int))]

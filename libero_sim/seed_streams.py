"""Named seed streams: every seed the project derives (a recording's placements, an evaluation
trial's placement, its camera shift, the policy's noise at each request) is a NumPy SeedSequence
over a tuple of parts naming what it is for, so the same trial gets the same seed on every run,
process and machine, and two purposes never share a stream. A string part enters as its CRC-32,
not Python's hash(), which is salted per process."""

from __future__ import annotations

import zlib

import numpy as np


def stream(*parts: str | int) -> np.random.SeedSequence:
    """The seed sequence of `parts`, in order (an int as itself, a string as its CRC-32)."""
    return np.random.SeedSequence([zlib.crc32(p.encode()) if isinstance(p, str) else p for p in parts])

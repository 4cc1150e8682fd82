"""Learning rate: linear warmup, then cosine decay from the peak to the end value over the stage.

The same shape as openpi's and LeRobot's CosineDecayWithWarmupSchedulerConfig (warmup from
peak / (warmup + 1)). A pure function of the step: the schedule's state is the step itself, saved
in every checkpoint.
"""

from __future__ import annotations

import math


def learning_rate(step: int, *, warmup: int, total: int, peak: float, end: float) -> float:
    """Learning rate of step `step` (0-based) of a stage of `total` steps."""
    if step < warmup:
        start = peak / (warmup + 1)
        return start + (peak - start) * step / warmup
    decay = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / decay)
    return end + (peak - end) * 0.5 * (1 + math.cos(math.pi * progress))

"""The statistics of the results: success rates with Wilson intervals (evaluation/report.py's),
the difference of two rates with Newcombe's interval, and the spread over seeds."""

from __future__ import annotations

import math
import statistics
from typing import Any

from evaluation.report import wilson

DIFFERENCE_METHOD = ("Newcombe's hybrid score interval (his method 10, from the two Wilson intervals) for the difference of two "
                     "independent proportions, over all trials pooled across tasks and seeds; the variants are evaluated on the same "
                     "init states, a pairing it does not use, which makes it wider than a paired interval when outcomes on an init "
                     "state tend to agree")


def rate(successes: int, trials: int) -> dict[str, Any]:
    lo, hi = wilson(successes, trials)
    return {"successes": successes, "trials": trials, "rate": successes / trials if trials else 0.0, "ci95": [lo, hi]}


def newcombe_difference(k1: int, n1: int, k2: int, n2: int) -> dict[str, Any]:
    """p1 - p2 with its 95% interval (Newcombe 1998, Statistics in Medicine 17:873, method 10)."""
    p1, p2 = k1 / n1, k2 / n2
    (l1, u1), (l2, u2) = wilson(k1, n1), wilson(k2, n2)
    d = p1 - p2
    return {"difference": d, "ci95": [d - math.hypot(p1 - l1, u2 - p2), d + math.hypot(u1 - p1, p2 - l2)]}


def seed_spread(rates: list[float]) -> dict[str, Any]:
    """Mean, sample standard deviation (None for one seed), min and max of per-seed rates."""
    return {"seeds": len(rates), "mean": statistics.fmean(rates) if rates else None, "sd": statistics.stdev(rates) if len(rates) > 1 else None,
            "min": min(rates, default=None), "max": max(rates, default=None)}

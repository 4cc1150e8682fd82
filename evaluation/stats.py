"""The statistics of success rates: a rate with its Wilson interval, the difference of two rates with
Newcombe's interval (independent trials) and Tango's (matched trials), and the spread over seeds.
Reports, comparisons and the experiment's results all use these."""

from __future__ import annotations

import math
import statistics
from typing import Any

Z95 = 1.959963984540054  # two-sided 95% normal quantile


def wilson(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial rate (sound at 0 and at n successes, unlike the normal one)."""
    if trials == 0:
        return (0.0, 1.0)
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return (max(0.0, centre - half), min(1.0, centre + half))


def rate(successes: int, trials: int) -> dict[str, Any]:
    lo, hi = wilson(successes, trials)
    return {"successes": successes, "trials": trials, "rate": successes / trials if trials else 0.0, "ci95": [lo, hi]}


def newcombe_difference(k1: int, n1: int, k2: int, n2: int) -> dict[str, Any]:
    """p1 - p2 with its 95% interval (Newcombe 1998, Statistics in Medicine 17:873, method 10)."""
    p1, p2 = k1 / n1, k2 / n2
    (l1, u1), (l2, u2) = wilson(k1, n1), wilson(k2, n2)
    d = p1 - p2
    return {"difference": d, "ci95": [d - math.hypot(p1 - l1, u2 - p2), d + math.hypot(u1 - p1, p2 - l2)]}


def paired_difference(only_a: int, only_b: int, pairs: int) -> dict[str, Any]:
    """p_a - p_b over `pairs` matched trials, of which a alone succeeded in `only_a` and b alone in
    `only_b`, with Tango's 95% score interval: the differences whose score statistic is within
    Z95. At a difference of 0 the statistic is McNemar's, so the interval excludes 0 exactly when
    McNemar's test (uncorrected) rejects at 5%."""
    if not 0 <= only_a + only_b <= pairs or min(only_a, only_b) < 0 or pairs < 1:
        raise ValueError(f"paired counts {only_a}, {only_b} of {pairs} pairs")
    d = (only_a - only_b) / pairs

    def score(delta: float) -> float:  # decreasing in delta, 0 at d
        variance = 2 * _restricted_only_b(only_a, only_b, pairs, delta) + delta - delta * delta
        return (only_a - only_b - pairs * delta) / math.sqrt(pairs * variance)

    def solve(lo: float, hi: float, target: float) -> float:  # score(lo) >= target >= score(hi), lo and hi inside (-1, 1)
        for _ in range(100):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if score(mid) > target else (lo, mid)
        return (lo + hi) / 2

    edge = 1 - 1e-12
    lower = -1.0 if d <= -edge or score(-edge) <= Z95 else solve(-edge, d, Z95)
    upper = 1.0 if d >= edge or score(edge) >= -Z95 else solve(d, edge, -Z95)
    return {"difference": d, "ci95": [lower, upper], "pairs": pairs, "only_a": only_a, "only_b": only_b}


def _restricted_only_b(only_a: int, only_b: int, pairs: int, delta: float) -> float:
    """The maximum-likelihood probability that b alone succeeds, given p_a - p_b = delta: the
    positive root of 2n q^2 + W q - only_b delta (1 - delta) = 0, W = -only_a - only_b + (2n - only_a + only_b) delta."""
    w = -only_a - only_b + (2 * pairs - only_a + only_b) * delta
    return (math.sqrt(w * w + 8 * pairs * only_b * delta * (1 - delta)) - w) / (4 * pairs)


def seed_spread(rates: list[float]) -> dict[str, Any]:
    """Mean, sample standard deviation (None for one seed), min and max of per-seed rates."""
    return {
        "seeds": len(rates),
        "mean": statistics.fmean(rates) if rates else None,
        "sd": statistics.stdev(rates) if len(rates) > 1 else None,
        "min": min(rates, default=None),
        "max": max(rates, default=None),
    }

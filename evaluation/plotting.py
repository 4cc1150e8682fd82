"""What the result figures share (evaluation's report and comparison, the experiment's figures):
matplotlib without a display, error bars from a row's 95% interval, points per training seed, and
one way to save."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (no display on servers and CI), imported when a figure is drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def interval_errors(rows: list[dict[str, Any]], value: str = "rate") -> list[list[float]]:
    """matplotlib's yerr of rows with a `value` (a rate, a difference) and its ci95, clipped at 0:
    at 0 or n successes the interval's end equals the rate up to rounding."""
    return [[max(0.0, r[value] - r["ci95"][0]) for r in rows], [max(0.0, r["ci95"][1] - r[value]) for r in rows]]


def seed_points(ax: Any, x: float, rates: list[float], label: str | None = "one seed") -> None:
    """Each training seed's rate as a black point about x (spread a little, so equal rates stay
    visible), over the pooled rate drawn there."""
    n = len(rates)
    xs = [x + 0.3 * (k - (n - 1) / 2) / max(1, n - 1) for k in range(n)]
    ax.scatter(xs, rates, s=14, color="black", zorder=3, label=label)


def save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path

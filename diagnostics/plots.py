"""Figures of `g3vla-cache compare`: the cache-wide histogram of median-depth log-ratios, one
frame's ground-truth and teacher depth maps with their residual, and one frame of every teacher
side by side.

Figures are built on `matplotlib.figure.Figure` directly (no pyplot), which renders with the Agg
canvas and leaves the process-wide backend and figure registry alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.colors import Colormap
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from diagnostics.depth_stats import map_log_ratios

# Pixels outside a map's gate are NaN and drawn in this colour.
_UNGATED = "0.85"
_DPI = 100


@dataclass(frozen=True)
class FramePanel:
    """One camera of one frame, ready to draw. Maps are (H, W) float arrays."""

    camera: str
    gt_log_z: np.ndarray  # NaN outside the ground truth's gate
    teacher_log_z: np.ndarray  # shifted by -log_ratio; NaN outside the teacher's gate
    residual: np.ndarray  # normalised teacher minus normalised GT; NaN outside the joint gate
    log_ratio: float  # NaN when no pixel is gated in both
    si_error: float  # NaN when undefined


def plot_log_ratio_histograms(log_ratios: dict[str, np.ndarray], path: Path) -> None:
    """One histogram per camera of the per-frame log-ratios (NaN entries are left out)."""
    fig = Figure(figsize=(4.2 * len(log_ratios), 3.4), layout="constrained")
    axes = fig.subplots(1, len(log_ratios), squeeze=False)[0]
    for ax, (camera, values) in zip(axes, log_ratios.items(), strict=True):
        values = values[np.isfinite(values)]
        ax.set_title(f"{camera}: {values.size} frames")
        ax.set_xlabel("log(teacher median depth / GT median depth)")
        ax.set_ylabel("frames")
        if values.size == 0:
            _say(ax, "no frame with pixels gated in both")
            continue
        ax.hist(values, bins=int(np.clip(values.size // 4, 10, 60)), color="tab:blue")
        median = float(np.median(values))
        ax.axvline(median, color="k", linestyle="--", label=f"median {median:+.3f} (x{np.exp(median):.3g})")
        ax.legend(loc="best", fontsize="small")
        ax.xaxis.set_major_locator(MaxNLocator(5))
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    fig.suptitle("Teacher vs ground truth: median-depth log-ratio per frame")
    fig.savefig(path, dpi=_DPI)


def plot_frame(panels: list[FramePanel], index: int, path: Path) -> None:
    """Per camera (rows): GT log z and shifted teacher log z on one colour scale, and the residual."""
    fig = Figure(figsize=(12.5, 3.6 * len(panels)), layout="constrained")
    axes = fig.subplots(len(panels), 3, squeeze=False)
    for row, panel in zip(axes, panels, strict=True):
        _plot_depths(fig, row[0], row[1], panel)
        _plot_residual(fig, row[2], panel)
    fig.suptitle(f"frame {index}: depth on one colour scale per camera; grey = not gated")
    fig.savefig(path, dpi=_DPI)


def _plot_depths(fig: Figure, ax_gt: Axes, ax_teacher: Axes, panel: FramePanel) -> None:
    both = np.concatenate([m[np.isfinite(m)] for m in (panel.gt_log_z, panel.teacher_log_z)])
    # Percentiles rather than min/max, so a few far pixels do not flatten the whole map.
    vmin, vmax = np.percentile(both, [1, 99]) if both.size else (0.0, 1.0)
    for ax, image, title in (
        (ax_gt, panel.gt_log_z, f"{panel.camera}: GT log z"),
        (ax_teacher, panel.teacher_log_z, f"{panel.camera}: teacher log z - r  (r = {_number(panel.log_ratio, '+.3f')})"),
    ):
        im = ax.imshow(image, cmap=_with_bad("viridis"), vmin=vmin, vmax=vmax, interpolation="nearest")
        ax.set_title(title, fontsize="medium")
        ax.set_axis_off()
    fig.colorbar(im, ax=[ax_gt, ax_teacher], shrink=0.9, label="log z")


def _plot_residual(fig: Figure, ax: Axes, panel: FramePanel) -> None:
    finite = np.abs(panel.residual[np.isfinite(panel.residual)])
    limit = float(np.percentile(finite, 99)) if finite.size else 0.0
    limit = limit if limit > 0 else 1.0  # an empty or all-zero residual still needs a colour range
    im = ax.imshow(panel.residual, cmap=_with_bad("RdBu_r"), vmin=-limit, vmax=limit, interpolation="nearest")
    ax.set_title(f"{panel.camera}: residual after normalisation (SI error {_number(panel.si_error, '.3f')})", fontsize="medium")
    ax.set_axis_off()
    if not finite.size:
        _say(ax, "no pixel gated in both" if np.isnan(panel.log_ratio) else "undefined: a map is flat")
    fig.colorbar(im, ax=ax, shrink=0.9, label="teacher - GT (in MADs)")


def _with_bad(name: str) -> Colormap:
    return colormaps[name].with_extremes(bad=_UNGATED)


def _say(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes)


def _number(x: float, spec: str) -> str:
    return "n/a" if np.isnan(x) else format(x, spec)


def plot_teachers_frame(
    cameras: list[str],
    gt_log_z: np.ndarray,
    gt_gate: np.ndarray,
    teachers: list[tuple[str, np.ndarray, np.ndarray]],
    index: int,
    path: Path,
) -> None:
    """One frame for every teacher: per camera (rows), the ground truth and each teacher's log z
    (columns), each teacher shifted by its map's median log-ratio so that all share the row's
    colour scale. `teachers`: (label, log z (V, H, W), gate (V, H, W))."""
    columns = 1 + len(teachers)
    fig = Figure(figsize=(3.3 * columns + 1.0, 3.2 * len(cameras)), layout="constrained")
    axes = fig.subplots(len(cameras), columns, squeeze=False)
    shifts = [np.nan_to_num(map_log_ratios(log_z, gt_log_z, gate & gt_gate)) for _, log_z, gate in teachers]
    for c, (row, camera) in enumerate(zip(axes, cameras, strict=True)):
        maps = [("GT", np.where(gt_gate[c], gt_log_z[c], np.nan))]
        maps += [
            (label, np.where(gate[c], log_z[c] - shift[c], np.nan)) for (label, log_z, gate), shift in zip(teachers, shifts, strict=True)
        ]
        finite = np.concatenate([m[np.isfinite(m)] for _, m in maps])
        vmin, vmax = np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0)
        for ax, (label, image) in zip(row, maps, strict=True):
            im = ax.imshow(image, cmap=_with_bad("viridis"), vmin=vmin, vmax=vmax, interpolation="nearest")
            ax.set_title(f"{camera}: {label}", fontsize="small")
            ax.set_axis_off()
        fig.colorbar(im, ax=list(row), shrink=0.9, label="log z (teachers shifted to GT median)")
    fig.suptitle(f"frame {index}: every teacher on the same frame; grey = not gated")
    fig.savefig(path, dpi=_DPI)

"""Teacher versus ground-truth depth (`g3vla-cache compare`; the paper's appendix diagnostics).

Definitions, per frame and camera (one "map"), over the *joint gate* M: the pixels supervised in
both caches (sigmoid(conf_logit) > the cache's own tau, and the view valid), on log z as float64:

- log-ratio r = log median(exp(log_z_teacher[M])) - log median(exp(log_z_gt[M])): the log of the
  teacher's median depth over the ground truth's. The teacher's depth is not metric, so r is its
  per-map scale; NaN when M is empty.
- frame score: mean of |r| over the frame's cameras with r defined (NaN if none); frames are ranked
  by it, worst first, frames with no score last.
- robust normalisation of a map's values x = log_z[M]: x_hat = (x - median(x)) / MAD(x), with
  MAD(x) = median(|x - median(x)|). Undefined when MAD is 0 (a flat map).
- scale-invariant error e = sqrt(mean((x_hat_teacher - x_hat_gt)^2)), in units of MADs. Subtracting
  the median removes the scale (r), dividing by the MAD also removes a power law z -> a z^b (b > 0),
  so e measures only the shape of the depth map. NaN when M is empty or either map is flat.
- gate pass rate of a camera: the fraction of its pixels, over the frames compared, that pass the
  teacher's gate, the ground truth's gate, and both.

Frames are read one at a time; only a few numbers per frame are kept.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cache_schemas.errors import CacheError
from cache_schemas.format import RESOLUTION, Cache
from cache_schemas.rows import CacheRows
from diagnostics.depth_stats import check_comparable, gated_log_depth, map_log_ratios
from diagnostics.plots import FramePanel, plot_frame, plot_log_ratio_histograms
from diagnostics.sampling import spread_rows

HISTOGRAM_FILE = "log_ratio_hist.png"
REPORT_FILE = "report.json"
_WORST_SHOWN = 10  # frames listed by format_comparison


def robust_normalise(x: np.ndarray) -> np.ndarray | None:
    median = np.median(x)
    mad = np.median(np.abs(x - median))
    return None if mad == 0 else (x - median) / mad


def normalised_residual(teacher_values: np.ndarray, gt_values: np.ndarray) -> np.ndarray | None:
    """x_hat_teacher - x_hat_gt over the joint gate's values; None when undefined."""
    if teacher_values.size == 0:
        return None
    t, g = robust_normalise(teacher_values), robust_normalise(gt_values)
    return None if t is None or g is None else t - g


def scale_invariant_error(teacher_values: np.ndarray, gt_values: np.ndarray) -> float:
    residual = normalised_residual(teacher_values, gt_values)
    return math.nan if residual is None else float(np.sqrt(np.mean(residual**2)))


@dataclass(frozen=True)
class FrameComparison:
    log_ratio: np.ndarray  # (V,)
    si_error: np.ndarray  # (V,)
    passed: np.ndarray  # (3, V) pixels passing the teacher's gate, the GT's gate, both


def compare_frame(teacher_log_z: np.ndarray, teacher_gate: np.ndarray, gt_log_z: np.ndarray, gt_gate: np.ndarray) -> FrameComparison:
    """The numbers of one frame, from both caches' log z and gates (V, H, W)."""
    joint = teacher_gate & gt_gate
    si = [scale_invariant_error(t[m], g[m]) for t, g, m in zip(teacher_log_z, gt_log_z, joint, strict=True)]
    return FrameComparison(
        log_ratio=map_log_ratios(teacher_log_z, gt_log_z, joint),
        si_error=np.array(si),
        passed=np.stack([teacher_gate.sum((1, 2)), gt_gate.sum((1, 2)), joint.sum((1, 2))]),
    )


def frame_panels(
    cameras: list[str], teacher_log_z: np.ndarray, teacher_gate: np.ndarray, gt_log_z: np.ndarray, gt_gate: np.ndarray
) -> list[FramePanel]:
    """The drawable maps of one frame; the teacher is shifted by -r, as `align` does, so both maps
    share one colour scale."""
    result = compare_frame(teacher_log_z, teacher_gate, gt_log_z, gt_gate)
    panels = []
    for c, cam in enumerate(cameras):
        joint = teacher_gate[c] & gt_gate[c]
        shift = 0.0 if np.isnan(result.log_ratio[c]) else result.log_ratio[c]
        residual = np.full(joint.shape, np.nan)
        values = normalised_residual(teacher_log_z[c][joint], gt_log_z[c][joint])
        if values is not None:
            residual[joint] = values
        panels.append(
            FramePanel(
                camera=cam,
                gt_log_z=np.where(gt_gate[c], gt_log_z[c], np.nan),
                teacher_log_z=np.where(teacher_gate[c], teacher_log_z[c] - shift, np.nan),
                residual=residual,
                log_ratio=float(result.log_ratio[c]),
                si_error=float(result.si_error[c]),
            )
        )
    return panels


class _FrameReader:
    """One cache's gated log depth, one frame at a time (valid is small and read once)."""

    def __init__(self, cache: Cache):
        self.targets = CacheRows(cache.path / "targets")  # checks every chunk it reads
        self.valid = cache.array("valid")[:]
        self.tau = float(cache.attrs["gate_tau"])

    def read(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        return gated_log_depth(self.targets.read([row])[0], self.valid[row], self.tau)


def compare_caches(
    teacher: Cache, gt: Cache, frame: int | None = None, out_dir: Path | None = None, max_frames: int | None = None, progress: bool = False
) -> dict[str, Any]:
    """Compare a teacher cache with a ground-truth cache of the same dataset (module docstring).

    `max_frames` compares that many frames spread evenly over the cache (default all). With
    `out_dir`, writes report.json, the log-ratio histograms, and the depth maps of `frame` (default:
    the worst frame) there.
    """
    check_comparable(teacher, gt)
    if frame is not None and not 0 <= frame < teacher.num_frames:
        raise CacheError(f"frame {frame} is out of range for caches of {teacher.num_frames} frames")
    rows = spread_rows(np.arange(teacher.num_frames), max_frames)
    readers = _FrameReader(teacher), _FrameReader(gt)
    v = len(teacher.cameras)
    log_ratio, si_error = np.full((len(rows), v), np.nan), np.full((len(rows), v), np.nan)
    passed = np.zeros((3, v))
    for k, row in enumerate(tqdm(rows, unit="frame", desc="compare", disable=not progress)):
        result = compare_frame(*readers[0].read(int(row)), *readers[1].read(int(row)))
        log_ratio[k], si_error[k] = result.log_ratio, result.si_error
        passed += result.passed
    scores = _frame_scores(log_ratio)
    order = _rank(scores)
    plot_row = int(rows[order[0]]) if frame is None else frame
    report = _report(teacher, gt, rows, order, scores, log_ratio, si_error, passed / (len(rows) * RESOLUTION**2), plot_row)
    if out_dir is not None:
        _write_outputs(report, readers, teacher.cameras, log_ratio, out_dir)
    return report


def _frame_scores(log_ratio: np.ndarray) -> np.ndarray:
    defined = np.isfinite(log_ratio)
    total = np.where(defined, np.abs(log_ratio), 0.0).sum(1)
    count = defined.sum(1)
    return np.divide(total, count, out=np.full(len(count), np.nan), where=count > 0)


def _rank(scores: np.ndarray) -> np.ndarray:
    """Positions of the frames, worst score first; frames with no score last; ties by row."""
    return np.argsort(-np.where(np.isnan(scores), -np.inf, scores), kind="stable")


def _report(
    teacher: Cache,
    gt: Cache,
    rows: np.ndarray,
    order: np.ndarray,
    scores: np.ndarray,
    log_ratio: np.ndarray,
    si_error: np.ndarray,
    pass_rate: np.ndarray,
    plot_row: int,
) -> dict[str, Any]:
    cameras = teacher.cameras
    per_camera = {
        cam: {
            "gate_pass_rate": {"teacher": float(pass_rate[0, c]), "gt": float(pass_rate[1, c]), "both": float(pass_rate[2, c])},
            "log_ratio": _summary(log_ratio[:, c]),
            "si_error": _summary(si_error[:, c]),
            "maps_without_joint_pixels": int(np.isnan(log_ratio[:, c]).sum()),
        }
        for c, cam in enumerate(cameras)
    }
    frames = [
        {
            "index": int(rows[k]),
            "score": _number(scores[k]),
            "log_ratio": {cam: _number(log_ratio[k, c]) for c, cam in enumerate(cameras)},
            "si_error": {cam: _number(si_error[k, c]) for c, cam in enumerate(cameras)},
        }
        for k in order
    ]
    return {
        "teacher": _describe(teacher),
        "gt": _describe(gt),
        "dataset_fingerprint": gt.attrs["dataset"]["fingerprint"],
        "cameras": cameras,
        "frames_compared": len(rows),
        "num_frames": gt.num_frames,
        "per_camera": per_camera,
        "frames": frames,
        "plot_frame": plot_row,
        "plots": [],
    }


def _describe(cache: Cache) -> dict[str, Any]:
    t = cache.attrs["teacher"]
    return {"path": str(cache.path), "teacher": t["name"], "random_init": bool(t.get("random_init")), "tau": float(cache.attrs["gate_tau"])}


def _summary(values: np.ndarray) -> dict[str, float | None]:
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {"count": 0, "mean": None, "median": None, "std": None, "p5": None, "p95": None}
    p5, median, p95 = np.percentile(values, [5, 50, 95])
    return {
        "count": int(values.size),
        "mean": float(values.mean()),
        "median": float(median),
        "std": float(values.std()),
        "p5": float(p5),
        "p95": float(p95),
    }


def _number(x: float) -> float | None:
    """JSON has no NaN: an undefined number is null."""
    return None if math.isnan(x) else float(x)


def _write_outputs(
    report: dict[str, Any], readers: tuple[_FrameReader, _FrameReader], cameras: list[str], log_ratio: np.ndarray, out_dir: Path
) -> None:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    plot_log_ratio_histograms({cam: log_ratio[:, c] for c, cam in enumerate(cameras)}, out_dir / HISTOGRAM_FILE)
    row = report["plot_frame"]
    frame_file = f"frame_{row:06d}.png"
    plot_frame(frame_panels(cameras, *readers[0].read(row), *readers[1].read(row)), row, out_dir / frame_file)
    report["plots"] = [HISTOGRAM_FILE, frame_file]
    (out_dir / REPORT_FILE).write_text(json.dumps(report, indent=2))


def format_comparison(report: dict[str, Any]) -> str:
    t, g = report["teacher"], report["gt"]
    lines = [
        f"teacher    {t['path']} ({t['teacher']}{', RANDOM-INIT' if t['random_init'] else ''}; gate tau {t['tau']})",
        f"gt         {g['path']} ({g['teacher']}; gate tau {g['tau']})",
        f"frames     {report['frames_compared']} of {report['num_frames']} compared; cameras {', '.join(report['cameras'])}",
        "log-ratio  r = log(teacher median depth / GT median depth) over pixels gated in both; SI error in MADs of log z",
    ]
    for cam, e in report["per_camera"].items():
        p, r, s = e["gate_pass_rate"], e["log_ratio"], e["si_error"]
        lines.append(f"[{cam}] gate pass teacher {100 * p['teacher']:.1f}%  gt {100 * p['gt']:.1f}%  both {100 * p['both']:.1f}%")
        if r["count"]:
            lines.append(
                f"  r         median {r['median']:+.4f} (x{math.exp(r['median']):.4g})  mean {r['mean']:+.4f}  std {r['std']:.4f}  "
                f"p5 {r['p5']:+.4f}  p95 {r['p95']:+.4f}"
            )
        if s["count"]:
            lines.append(f"  SI error  median {s['median']:.4f}  mean {s['mean']:.4f}  p95 {s['p95']:.4f}")
        if e["maps_without_joint_pixels"]:
            lines.append(f"  {e['maps_without_joint_pixels']} frames with no pixel gated in both")
    lines.append(f"worst      frames by mean |r| over cameras: index, score, then r and SI error of {', '.join(report['cameras'])}")
    for f in report["frames"][:_WORST_SHOWN]:
        cells = "  ".join(f"{_fmt(f['log_ratio'][c], '+.4f')} {_fmt(f['si_error'][c], '.3f')}" for c in report["cameras"])
        lines.append(f"  {f['index']:>8}  {_fmt(f['score'], '.4f')}  {cells}")
    if report["plots"]:
        lines.append(f"plots      {', '.join(report['plots'])} (frame {report['plot_frame']})")
    return "\n".join(lines)


def _fmt(x: float | None, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)

"""Several teachers of one dataset against its ground truth, side by side (`g3vla-cache compare`
with more than one teacher cache; with one, the same table comes with diagnostics/compare.py's
detailed report).

Per teacher and camera, over the frames compared; each map (a frame's camera) is scored over its
joint gate M (pixels passing the teacher's gate and the ground truth's, on valid views), then the
maps' scores are averaged:

- SI log error: sqrt(mean(d^2) - mean(d)^2) with d = log z_teacher - log z_gt over M, the
  scale-invariant log error of Eigen et al. (2014) with lambda = 1; 0 for a teacher right up to scale.
- AbsRel and delta < 1.25 after median scaling of the map: z' = z_teacher * median(z_gt) /
  median(z_teacher) over M; AbsRel = mean(|z' - z_gt| / z_gt) and delta1 = the fraction of M with
  max(z' / z_gt, z_gt / z') < 1.25.
- gate rate: the fraction of the camera's pixels (on valid views) that pass the teacher's own gate
  at its cache's tau.
- cross-view agreement: the audit's check (diagnostics/consistency.py) on the teacher's own rays and
  depth, after one scale per *frame* (the median over all of the frame's joint pixels), so that a
  teacher whose views disagree in scale loses agreement; the fraction of this camera's points that
  land within 2% of the other camera's depth, averaged over pairs and a subsample of frames.
- frames/s: the teacher's recorded speed (cache_schemas/build_times.py), frames of all cameras per
  second of teacher-stage time on the machine that built it; n/a where no build was timed.

Random-weight teachers' rows say so on every row: their figures describe nothing but the code path.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cache_schemas.build_times import teacher_frames_per_s
from cache_schemas.errors import CacheError
from cache_schemas.format import LOG_Z, Cache
from cache_schemas.licences import is_non_commercial
from cache_schemas.rows import CacheRows
from diagnostics.consistency import cross_view_agreement
from diagnostics.depth_stats import check_comparable, gated_log_depth, log_median_depth
from diagnostics.plots import plot_teachers_frame
from diagnostics.sampling import spread_rows

TABLE_FILE = "teachers.json"
_AGREEMENT_FRAMES = 16  # frames subsampled for the cross-view check, as the audit does
DELTA = 1.25


@dataclass(frozen=True)
class MapScores:
    si_log: float
    abs_rel: float
    delta1: float


def map_scores(teacher_log_z: np.ndarray, gt_log_z: np.ndarray) -> MapScores | None:
    """The scores of one map from its joint-gate log depths (float64 vectors); None when empty."""
    if teacher_log_z.size == 0:
        return None
    d = teacher_log_z - gt_log_z
    si_log = math.sqrt(float(np.mean((d - d.mean()) ** 2)))  # = sqrt(mean(d^2) - mean(d)^2), without the cancellation
    scaled = np.exp(teacher_log_z + log_median_depth(gt_log_z) - log_median_depth(teacher_log_z))
    gt = np.exp(gt_log_z)
    ratio = np.maximum(scaled / gt, gt / scaled)
    return MapScores(si_log=si_log, abs_rel=float(np.mean(np.abs(scaled - gt) / gt)), delta1=float(np.mean(ratio < DELTA)))


class _Sums:
    """One teacher's running sums per camera."""

    def __init__(self, cameras: int):
        self.cameras = cameras
        self.scores: list[list[MapScores]] = [[] for _ in range(cameras)]
        self.agree: list[list[float]] = [[] for _ in range(cameras)]
        self.passed, self.counted = np.zeros(cameras), np.zeros(cameras)


class _Reader:
    """One cache's targets and valid views, one frame at a time."""

    def __init__(self, cache: Cache):
        self.cache = cache
        self.targets = CacheRows(cache.path / "targets")  # checks every chunk it reads
        self.valid = cache.array("valid")[:]
        self.tau = float(cache.attrs["gate_tau"])

    def read(self, row: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """targets (V, 4, H, W) float32, log z (V, H, W) float64 and the gate (V, H, W)."""
        targets = self.targets.read([row])[0].astype(np.float32)
        return (targets, *gated_log_depth(targets, self.valid[row], self.tau))


def compare_teachers(
    teachers: list[Cache],
    gt: Cache,
    frame: int | None = None,
    out_dir: Path | None = None,
    max_frames: int | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """The table (module docstring) of every teacher cache against `gt`; with `out_dir`, writes
    teachers.json, one Markdown table per camera and the depth maps of `frame` (default: the middle
    frame compared) for every teacher side by side."""
    if not teachers:
        raise CacheError("compare needs at least one teacher cache besides the ground truth")
    for t in teachers:
        check_comparable(t, gt)
    if frame is not None and not 0 <= frame < gt.num_frames:
        raise CacheError(f"frame {frame} is out of range for caches of {gt.num_frames} frames")
    rows = spread_rows(np.arange(gt.num_frames), max_frames)
    agreement_every = max(1, len(rows) // _AGREEMENT_FRAMES)
    gt_reader, readers = _Reader(gt), [_Reader(t) for t in teachers]
    K, c2w = gt.array("K").oindex[rows], gt.array("c2w").oindex[rows]
    sums = [_Sums(len(gt.cameras)) for _ in teachers]
    for k, row in enumerate(tqdm(rows, unit="frame", desc="compare teachers", disable=not progress)):
        _, gt_log_z, gt_gate = gt_reader.read(int(row))
        for reader, s in zip(readers, sums, strict=True):
            _add_frame(s, *reader.read(int(row)), gt_log_z, gt_gate, reader.valid[row], K[k], c2w[k], agreement=k % agreement_every == 0)
    plot_row = int(rows[len(rows) // 2]) if frame is None else frame
    report = {
        "gt": {"path": str(gt.path), "teacher": gt.attrs["teacher"]["name"]},
        "cameras": gt.cameras,
        "frames_compared": len(rows),
        "num_frames": gt.num_frames,
        "teachers": [_teacher_row(t, s) for t, s in zip(teachers, sums, strict=True)],
        "plot_frame": plot_row,
        "files": [],
    }
    if out_dir is not None:
        _write(report, gt_reader, readers, out_dir)
    return report


def _add_frame(
    s: _Sums,
    targets: np.ndarray,
    log_z: np.ndarray,
    gate: np.ndarray,
    gt_log_z: np.ndarray,
    gt_gate: np.ndarray,
    valid: np.ndarray,
    K: np.ndarray,
    c2w: np.ndarray,
    agreement: bool,
) -> None:
    joint = gate & gt_gate
    for c in range(s.cameras):
        if valid[c]:
            s.passed[c] += gate[c].sum()
            s.counted[c] += gate[c].size
        scores = map_scores(log_z[c][joint[c]], gt_log_z[c][joint[c]])
        if scores is not None:
            s.scores[c].append(scores)
    if not agreement or not joint.any() or s.cameras < 2:
        return
    # One scale for the whole frame, so views that disagree in scale do not agree in space.
    scaled = targets.copy()
    scaled[:, LOG_Z] += np.float32(log_median_depth(gt_log_z[joint]) - log_median_depth(log_z[joint]))
    for a in range(s.cameras):
        found = [cross_view_agreement(scaled[a], gate[a], c2w[a], scaled[b], gate[b], K[b], c2w[b]) for b in range(s.cameras) if b != a]
        found = [f for f in found if f.points]
        if found:
            s.agree[a].append(float(np.mean([f.agree for f in found])))


def _teacher_row(cache: Cache, s: _Sums) -> dict[str, Any]:
    t = cache.attrs["teacher"]
    per_camera = {}
    for c, cam in enumerate(cache.cameras):
        scores = s.scores[c]
        per_camera[cam] = {
            "maps": len(scores),
            "si_log": _mean([x.si_log for x in scores]),
            "abs_rel": _mean([x.abs_rel for x in scores]),
            "delta1": _mean([x.delta1 for x in scores]),
            "gate_rate": float(s.passed[c] / s.counted[c]) if s.counted[c] else None,
            "cross_view_agree": _mean(s.agree[c]),
        }
    return {
        "path": str(cache.path),
        "teacher": t["name"],
        "label": teacher_label(t),
        "random_init": bool(t.get("random_init")),
        "licence": t.get("licence"),
        "non_commercial": is_non_commercial(t.get("licence")),
        "frames_per_s": teacher_frames_per_s(cache.path),
        "tau": float(cache.attrs["gate_tau"]),
        "per_camera": per_camera,
    }


def teacher_label(t: dict[str, Any]) -> str:
    """A teacher as the table names it: its name and the configuration that tells two apart."""
    config = t.get("config") or {}
    detail = [str(config[k]) for k in ("preset", "condition_on_cameras") if k in config and config[k] not in (None, False)]
    if config.get("condition_on_cameras"):
        detail[-1] = "posed"
    return t["name"] + (f" ({', '.join(detail)})" if detail else "")


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def format_table(report: dict[str, Any], camera: str, markdown: bool = False) -> str:
    """One camera's table: a row per teacher."""
    head = ["teacher", "SI log", "AbsRel", "delta<1.25", "gate rate", "cross-view", "frames/s", "weights"]
    lines = []
    for row in report["teachers"]:
        e = row["per_camera"][camera]
        weights = (
            "RANDOM-INIT: figures meaningless"
            if row["random_init"]
            else (row["licence"] or "unknown licence") + (" (non-commercial)" if row["non_commercial"] else "")
        )
        lines.append(
            [
                row["label"],
                _fmt(e["si_log"], ".4f"),
                _fmt(e["abs_rel"], ".4f"),
                _fmt(e["delta1"], ".3f"),
                _fmt(e["gate_rate"], ".3f"),
                _fmt(e["cross_view_agree"], ".3f"),
                _fmt(row["frames_per_s"], ".1f"),
                weights,
            ]
        )
    if markdown:
        return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(cells) + " |" for cells in lines])
    widths = [max(len(x) for x in col) for col in zip(head, *lines, strict=True)]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(cells, widths, strict=True)).rstrip() for cells in [head, *lines])


def format_teachers(report: dict[str, Any]) -> str:
    lines = [
        f"ground truth {report['gt']['path']} ({report['gt']['teacher']}); "
        f"{report['frames_compared']} of {report['num_frames']} frames compared"
    ]
    for cam in report["cameras"]:
        lines += [f"[{cam}]", format_table(report, cam)]
    if report["files"]:
        lines.append(f"written    {', '.join(report['files'])}")
    return "\n".join(lines)


def _write(report: dict[str, Any], gt_reader: _Reader, readers: list[_Reader], out_dir: Path) -> None:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    row = report["plot_frame"]
    _, gt_log_z, gt_gate = gt_reader.read(row)
    maps = [
        (t["label"] + (" RANDOM-INIT" if t["random_init"] else ""), *reader.read(row)[1:])
        for t, reader in zip(report["teachers"], readers, strict=True)
    ]
    plot_file = f"teachers_frame_{row:06d}.png"
    plot_teachers_frame(report["cameras"], gt_log_z, gt_gate, maps, row, out_dir / plot_file)
    files = [TABLE_FILE, plot_file]
    for cam in report["cameras"]:
        name = f"teachers_{cam}.md"
        (out_dir / name).write_text(
            f"# {cam}: {report['frames_compared']} frames against {report['gt']['teacher']}\n\n{format_table(report, cam, markdown=True)}\n"
        )
        files.append(name)
    report["files"] = files
    (out_dir / TABLE_FILE).write_text(json.dumps(report, indent=2))


def _fmt(x: float | None, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)

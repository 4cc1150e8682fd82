"""A diagnostic cache whose teacher depth is rescaled, per frame and camera, to the ground truth's
median depth (`g3vla-cache align`).

log z' = log z - r, with r the median-depth log-ratio of the map to the ground truth over the
pixels gated in both (diagnostics.compare). What remains after this shift is the teacher's error in
depth *shape*, separated from its (non-metric) scale. Everything else is copied unchanged, in the
teacher cache's format and shard layout.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cache_schemas.errors import CacheError
from cache_schemas.format import LOG_Z, Cache, array_specs, create_cache, open_cache
from cache_schemas.rows import CacheRows
from cache_schemas.shard_writes import write_shard_arrays
from diagnostics.depth_stats import check_comparable, gated_log_depth, map_log_ratios

METHOD = "per-frame-camera median log-ratio"
# A map with no pixel gated in both caches has no measurable scale: it is left as it is.
NO_OVERLAP_SHIFT = 0.0


def align_cache(teacher: Cache, gt: Cache, out: Path, progress: bool = False) -> Path:
    """Write the aligned copy of `teacher` to `out` (which must not exist), shard by shard."""
    check_comparable(teacher, gt)
    out = Path(out)
    if out.exists():
        raise CacheError(f"{out} already exists; give a new path for the aligned cache")
    create_cache(
        out,
        num_frames=teacher.num_frames,
        cameras=teacher.cameras,
        shard_size=teacher.shard_size,
        with_rgb=bool(teacher.attrs["has_rgb"]),
        attrs=aligned_attrs(teacher, gt),
    )
    aligned = open_cache(out, mode="r+", require_complete=False)
    names = [spec.name for spec in array_specs(len(teacher.cameras), bool(teacher.attrs["has_rgb"]))]
    # The big arrays through the reader that checks every chunk (the small ones were checked on open).
    big = {name: CacheRows(teacher.path / name) for name in names if name in ("targets", "rgb")}
    for shard in tqdm(range(aligned.num_shards), unit="shard", desc="align", disable=not progress):
        start, stop = aligned.shard_bounds(shard)
        values = {name: big[name].read(np.arange(start, stop)) if name in big else teacher.array(name)[start:stop] for name in names}
        values["targets"] = shifted_targets(teacher, gt, start, stop, values["targets"], values["valid"])
        write_shard_arrays(aligned, shard, values)
    return out


def aligned_attrs(teacher: Cache, gt: Cache) -> dict[str, Any]:
    """The teacher cache's attributes (create_cache sets a new creation time) plus provenance."""
    attrs = {k: v for k, v in teacher.attrs.items() if k != "created_at"}
    attrs["aligned_to"] = {
        "method": METHOD,
        "shift": "log_z -= log median teacher depth - log median GT depth, over pixels gated in both caches",
        "no_overlap_shift": NO_OVERLAP_SHIFT,
        "source": {"path": str(Path(teacher.path).resolve()), "created_at": teacher.attrs["created_at"]},
        "gt": {
            "path": str(Path(gt.path).resolve()),
            "dataset_fingerprint": gt.attrs["dataset"]["fingerprint"],
            "teacher": gt.attrs["teacher"]["name"],
            "created_at": gt.attrs["created_at"],
            "tau": gt.attrs["gate_tau"],
        },
    }
    return attrs


def shifted_targets(teacher: Cache, gt: Cache, start: int, stop: int, targets: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The teacher's float16 targets of rows [start, stop) with log z shifted by -r per map."""
    log_z, gate = gated_log_depth(targets, valid, float(teacher.attrs["gate_tau"]))
    gt_log_z, gt_gate = gated_log_depth(gt.array("targets")[start:stop], gt.array("valid")[start:stop], float(gt.attrs["gate_tau"]))
    shift = np.stack([map_log_ratios(t, g, m) for t, g, m in zip(log_z, gt_log_z, gate & gt_gate, strict=True)])
    shift = np.where(np.isnan(shift), NO_OVERLAP_SHIFT, shift)
    out = targets.copy()
    # float16 -> float64 - 0 -> float16 is exact, so a map with r = 0 keeps its bytes.
    out[:, :, LOG_Z] = (log_z - shift[..., None, None]).astype(np.float16)
    return out

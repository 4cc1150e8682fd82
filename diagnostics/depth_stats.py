"""Cached depth as both `compare` and `align` read it: the joint-gate log depth of a frame and the
per-map log-ratio of two caches' median depths (definitions in diagnostics/compare.py)."""

from __future__ import annotations

import numpy as np

from cache_schemas.errors import CacheError
from cache_schemas.format import CONF_LOGIT, LOG_Z, Cache
from cache_schemas.gate import gate_mask


def check_comparable(teacher: Cache, gt: Cache) -> None:
    """Both caches must hold every frame of the same dataset, with the same cameras."""
    for cache in (teacher, gt):
        # A shard never written reads as zeros, and conf_logit 0 passes the gate (sigmoid 0.5 > tau).
        if not cache.is_complete():
            raise CacheError(f"{cache.path} is incomplete; finish its build before comparing it")
    ft, fg = teacher.attrs["dataset"]["fingerprint"], gt.attrs["dataset"]["fingerprint"]
    if ft != fg:
        raise CacheError(f"{teacher.path} and {gt.path} were built from different datasets (fingerprint {ft[:12]} != {fg[:12]})")
    if teacher.num_frames != gt.num_frames:
        raise CacheError(f"{teacher.path} has {teacher.num_frames} frames but {gt.path} has {gt.num_frames}")
    if teacher.cameras != gt.cameras:
        raise CacheError(f"{teacher.path} has cameras {teacher.cameras} but {gt.path} has {gt.cameras}")


def gated_log_depth(targets: np.ndarray, valid: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """log z as float64 and the supervision gate, from targets (..., V, 4, H, W) and valid (..., V)."""
    log_z = targets[..., LOG_Z, :, :].astype(np.float64)
    gate = gate_mask(targets[..., CONF_LOGIT, :, :], tau) & valid[..., None, None]
    return log_z, gate


def log_median_depth(log_z: np.ndarray) -> float:
    # The median of depth, not of log depth: they differ when the pixel count is even.
    return float(np.log(np.median(np.exp(log_z))))


def map_log_ratios(teacher_log_z: np.ndarray, gt_log_z: np.ndarray, joint: np.ndarray) -> np.ndarray:
    """r per camera of one frame, maps (V, H, W); NaN where the joint gate is empty."""
    return np.array(
        [
            log_median_depth(t[m]) - log_median_depth(g[m]) if m.any() else np.nan
            for t, g, m in zip(teacher_log_z, gt_log_z, joint, strict=True)
        ]
    )

"""Pipeline step: dataset frames -> the cache's OpenCV-convention 224 frames (docs/design.md rule 3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cache_schemas.camera import ImageTransform
from cache_schemas.format import RESOLUTION
from cache_schemas.frames import convert_view
from cache_schemas.profiles import DatasetProfile
from pipeline.sources.lerobot_source import FrameBatch


@dataclass(frozen=True)
class ConvertedBatch:
    """n frames, V views each, in cache order."""

    rgb: np.ndarray  # (n, V, H, W, 3) uint8
    depth: np.ndarray | None  # (n, V, H, W) float32
    K: np.ndarray  # (n, V, 3, 3) float64
    c2w: np.ndarray  # (n, V, 4, 4) float64


def convert_batch(batch: FrameBatch, profile: DatasetProfile, output_transform: ImageTransform, size: int = RESOLUTION) -> ConvertedBatch:
    n, v = len(batch.index), len(profile.cameras)
    rgb = np.empty((n, v, size, size, 3), np.uint8)
    has_depth = all(batch.cameras[c.name].depth is not None for c in profile.cameras)
    depth = np.empty((n, v, size, size), np.float32) if has_depth else None
    K = np.empty((n, v, 3, 3))
    c2w = np.empty((n, v, 4, 4))
    for j, cam in enumerate(profile.cameras):
        frames = batch.cameras[cam.name]
        for i in range(n):
            view = convert_view(
                frames.rgb[i],
                None if frames.depth is None else frames.depth[i],
                frames.K[i],
                frames.c2w[i],
                cam.transform,
                output_transform,
                size,
            )
            rgb[i, j], K[i, j], c2w[i, j] = view.rgb, view.K, view.c2w
            if depth is not None:
                depth[i, j] = view.depth
    return ConvertedBatch(rgb=rgb, depth=depth, K=K, c2w=c2w)

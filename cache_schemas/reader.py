"""Random access to a cache by LeRobot global index: one frame (`reader[i]`), or whole batches of
rows through the `targets` and `rgb` row readers (what the trainer's data loader does).

The small per-frame arrays (K, c2w, valid, indices: 100 bytes a view) are read once into memory;
a frame then costs two chunk reads (targets, rgb) through `CacheRows`. Safe to hand to DataLoader
workers (CacheRows reopens its files per process).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cache_schemas.format import open_cache
from cache_schemas.rows import CacheRows


@dataclass(frozen=True)
class CacheFrame:
    index: int
    episode_index: int
    frame_index: int
    targets: np.ndarray  # (V, 4, H, W) float32: ray_x, ray_y, log_z, conf_logit
    K: np.ndarray  # (V, 3, 3) float32
    c2w: np.ndarray  # (V, 4, 4) float32
    valid: np.ndarray  # (V,) bool
    rgb: np.ndarray | None  # (V, 3, H, W) uint8, the frames the teacher saw


class CacheReader:
    def __init__(self, path: Path, require_complete: bool = True):
        self.path = Path(path)
        cache = open_cache(self.path, require_complete=require_complete)
        self.cache = cache
        self.attrs = cache.attrs
        self.cameras = cache.cameras
        self.has_rgb = bool(self.attrs["has_rgb"])
        self.K = cache.array("K")[:]
        self.c2w = cache.array("c2w")[:]
        self.valid = cache.array("valid")[:]
        self.episode_index = cache.array("episode_index")[:]
        self.frame_index = cache.array("frame_index")[:]
        self.targets = CacheRows(self.path / "targets")
        self.rgb = CacheRows(self.path / "rgb") if self.has_rgb else None

    def __len__(self) -> int:
        return len(self.episode_index)

    def written_rows(self) -> np.ndarray:
        """Global indices of the rows of finished shards (rows of unfinished shards hold fill values)."""
        done = np.flatnonzero(self.cache.done_mask())
        if not len(done):
            return np.empty(0, np.int64)
        return np.concatenate([np.arange(*self.cache.shard_bounds(int(s)), dtype=np.int64) for s in done])

    def __getitem__(self, index: int) -> CacheFrame:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for a cache of {len(self)} frames")
        return CacheFrame(
            index=index,
            episode_index=int(self.episode_index[index]),
            frame_index=int(self.frame_index[index]),
            targets=self.targets.read([index])[0].astype(np.float32),
            K=self.K[index],
            c2w=self.c2w[index],
            valid=self.valid[index],
            rgb=self.rgb.read([index])[0] if self.rgb is not None else None,
        )

"""Random access to a cache by LeRobot global index, for training.

The small per-frame arrays (K, c2w, valid, indices: 100 bytes a view) are read once into memory;
a sample then costs two chunk reads (targets, rgb), one inner chunk each. The Zarr group is opened
lazily in each process, so a reader can be handed to DataLoader workers.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from cache_schemas.format import open_cache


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
        self.attrs = cache.attrs
        self.cameras = cache.cameras
        self.has_rgb = bool(self.attrs["has_rgb"])
        self.K = cache.array("K")[:]
        self.c2w = cache.array("c2w")[:]
        self.valid = cache.array("valid")[:]
        self.episode_index = cache.array("episode_index")[:]
        self.frame_index = cache.array("frame_index")[:]
        self._arrays: dict[str, zarr.Array] | None = None
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.episode_index)

    def _opened(self) -> dict[str, zarr.Array]:
        # Array handles are looked up once (each group lookup reads metadata from disk), and again in
        # a forked DataLoader worker, which must not share the parent's handles.
        if self._arrays is None or self._pid != os.getpid():
            cache = open_cache(self.path, require_complete=False)
            self._arrays = {name: cache.array(name) for name in ("targets", "rgb") if name in cache.group}
            self._pid = os.getpid()
        return self._arrays

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_arrays"] = None
        return state

    def __getitem__(self, index: int) -> CacheFrame:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for a cache of {len(self)} frames")
        arrays = self._opened()
        return CacheFrame(
            index=index,
            episode_index=int(self.episode_index[index]),
            frame_index=int(self.frame_index[index]),
            targets=arrays["targets"][index].astype(np.float32),
            K=self.K[index],
            c2w=self.c2w[index],
            valid=self.valid[index],
            rgb=arrays["rgb"][index] if self.has_rgb else None,
        )

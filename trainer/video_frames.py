"""Frames decoded from a LeRobot dataset's videos, for caches built without `rgb`.

Each camera of the cache names its video feature and transforms in the cache attributes (the
profile the pipeline built with, and the conventions). Frames are found and decoded by
`cache_schemas.video` and converted by `cache_schemas.frames.convert_image`, the image half of the
pipeline's own conversion, so the trainer sees the image the teacher saw (docs/design.md, "Data
flow"). K and c2w always come from the cache.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cache_schemas.camera import ImageTransform
from cache_schemas.frames import convert_image
from cache_schemas.profiles import DatasetProfile
from cache_schemas.video import decode_episode_frames, episode_video


@dataclass(frozen=True)
class CameraVideo:
    name: str
    rgb_key: str
    output_transform: ImageTransform  # the dataset's frame -> the cache's


def cameras_from_attrs(attrs: dict) -> list[CameraVideo]:
    profile = DatasetProfile.from_attrs(attrs["dataset"]["profile"])
    conventions = attrs["conventions"]["cameras"]
    out = []
    for name in attrs["cameras"]:
        cam = profile.camera(name)
        out.append(CameraVideo(name, cam.rgb_key, ImageTransform.parse(conventions[name]["output_transform"])))
    return out


class VideoFrames:
    """`read(rows)` -> (n, V, 3, size, size) uint8 frames of the given global indices."""

    def __init__(
        self,
        root: Path,
        meta,
        cameras: list[CameraVideo],
        episode_index: np.ndarray,
        timestamp: np.ndarray,
        size: int,
        backend: str = "pyav",
    ):
        self.root = Path(root)
        self.cameras = cameras
        self.size = size
        self.backend = backend
        self.episode_index = episode_index
        self.timestamp = timestamp
        # Per camera and episode: (video file, offset of the episode in it). Plain data, so the object
        # pickles cheaply into DataLoader workers.
        self.videos: dict[tuple[int, int], tuple[Path, float]] = {}
        for ep in np.unique(episode_index).tolist():
            for c, cam in enumerate(cameras):
                self.videos[(c, int(ep))] = episode_video(self.root, meta, int(ep), cam.rgb_key)

    def read(self, rows: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.int64)
        out = np.empty((len(rows), len(self.cameras), 3, self.size, self.size), np.uint8)
        # One decode call per (camera, episode): lerobot seeks once and decodes forward in order.
        for c, cam in enumerate(self.cameras):
            for ep in np.unique(self.episode_index[rows]).tolist():
                sel = np.flatnonzero(self.episode_index[rows] == ep)
                path, start = self.videos[(c, ep)]
                frames = decode_episode_frames(path, start, self.timestamp[rows[sel]], self.backend)
                for k, frame in zip(sel, frames, strict=True):
                    out[k, c] = convert_image(frame, cam.output_transform, self.size).transpose(2, 0, 1)
        return out

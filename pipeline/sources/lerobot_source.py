"""Read frames of a LeRobot v3 dataset on disk through lerobot's own classes.

The unit of reading is a contiguous range of global indices (a shard): each episode's part of the
range is decoded in order from its video file, which is what makes a batch job fast (random access
pays for opening and seeking the video per frame; docs/design.md, "Facts the code relies on").
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cache_schemas.errors import DatasetError
from cache_schemas.fingerprint import dataset_fingerprint, profile_feature_keys
from cache_schemas.lerobot_dataset import open_lerobot_dataset
from cache_schemas.profiles import TASK_INDEX_KEY, CameraProfile, DatasetProfile
from cache_schemas.video import decode_episode_frames, episode_video


@dataclass(frozen=True)
class CameraFrames:
    """n frames of one camera, as the dataset stores them, with pinhole-camera calibration."""

    rgb: np.ndarray  # (n, H, W, 3) uint8
    depth: np.ndarray | None  # (n, H, W) float32 metres; NaN where the sensor gave no depth
    K: np.ndarray  # (n, 3, 3) float64
    c2w: np.ndarray  # (n, 4, 4) float64


@dataclass(frozen=True)
class FrameBatch:
    index: np.ndarray  # (n,) int64 global index
    episode_index: np.ndarray  # (n,) int64
    frame_index: np.ndarray  # (n,) int64
    cameras: dict[str, CameraFrames]


class LeRobotSource:
    """A LeRobot v3 dataset on disk plus the profile that says how to read its cameras."""

    def __init__(self, root: Path, profile: DatasetProfile, repo_id: str | None = None, video_backend: str = "pyav"):
        self.root = Path(root)
        self.dataset = open_lerobot_dataset(self.root, repo_id, video_backend)
        self.repo_id = self.dataset.repo_id
        self.profile = profile
        self.video_backend = video_backend
        self.meta = self.dataset.meta
        if not profile.cameras:
            raise DatasetError(f"profile '{profile.name}' names no camera")
        for cam in profile.cameras:
            cam.check_complete(self.meta.features)
            if cam.rgb_key not in self.meta.video_keys:
                raise DatasetError(f"camera '{cam.name}': '{cam.rgb_key}' is not a video feature")
        self._columns = self.dataset.hf_dataset.with_format("numpy")
        self._tasks = {int(i): str(t) for t, i in zip(self.meta.tasks.index, self.meta.tasks["task_index"], strict=True)}
        self._check_index_order()

    @property
    def num_frames(self) -> int:
        return int(self.meta.total_frames)

    @property
    def num_episodes(self) -> int:
        return int(self.meta.total_episodes)

    @property
    def fps(self) -> int:
        return int(self.meta.fps)

    @functools.cache  # noqa: B019 -- one source per build; the metadata files are hashed once
    def fingerprint(self) -> str:
        return dataset_fingerprint(self.root, profile_feature_keys(self.profile.as_attrs()))

    def describe(self) -> dict:
        return {
            "repo_id": self.repo_id,
            "root": str(self.root.resolve()),
            "codebase_version": str(self.meta.info.codebase_version),
            "fps": self.fps,
            "num_frames": self.num_frames,
            "num_episodes": self.num_episodes,
            "fingerprint": self.fingerprint(),
            "profile": self.profile.as_attrs(),
        }

    def _check_index_order(self) -> None:
        index = self._columns["index"][:]
        if len(index) != self.num_frames or not np.array_equal(index, np.arange(self.num_frames)):
            raise DatasetError(f"{self.root}: frame rows are not the global indices 0..{self.num_frames - 1} in order")

    def check_calibration(self, block: int = 8192) -> None:
        """Validate the calibration of every frame up front (cheap: a few columns, read in blocks so
        memory does not grow with the dataset), so a bad K or pose fails before any shard is written."""
        for cam in self.profile.cameras:
            for start in range(0, self.num_frames, block):
                self._calibration(cam, start, min(start + block, self.num_frames))

    def read(self, start: int, stop: int, with_depth: bool) -> FrameBatch:
        """Frames [start, stop) of every profile camera."""
        rows = self._columns[start:stop]
        episode_index = rows["episode_index"].astype(np.int64)
        cameras = {}
        for cam in self.profile.cameras:
            K, c2w = self._calibration(cam, start, stop, rows)
            rgb = self._decode(cam.rgb_key, rows, depth=False)
            depth = None
            if with_depth:
                if cam.depth_key is None:
                    raise DatasetError(f"camera '{cam.name}' has no depth feature, which this teacher needs")
                depth = self._decode(cam.depth_key, rows, depth=True)
            cameras[cam.name] = CameraFrames(rgb=rgb, depth=depth, K=K, c2w=c2w)
        return FrameBatch(
            index=rows["index"].astype(np.int64),
            episode_index=episode_index,
            frame_index=rows["frame_index"].astype(np.int64),
            cameras=cameras,
        )

    def _calibration(self, cam: CameraProfile, start: int, stop: int, rows: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
        n = stop - start
        if rows is None:
            rows = self._columns.select_columns(cam.calibration_keys())[start:stop] if cam.calibration_keys() else {}
        height, width = self.meta.features[cam.rgb_key]["shape"][:2]
        if cam.hand_eye is not None:
            K = np.broadcast_to(cam.hand_eye.intrinsics(height, width), (n, 3, 3))
            c2w = cam.hand_eye.c2w(np.asarray(rows[cam.hand_eye.state_key]).reshape(n, -1))
        elif cam.per_task is not None:
            K, c2w = np.empty((n, 3, 3)), np.empty((n, 4, 4))
            task_index = np.asarray(rows[TASK_INDEX_KEY])
            for t in np.unique(task_index).tolist():
                at = task_index == t
                K[at], c2w[at] = cam.per_task.lookup(self._tasks[int(t)], height, width)
        else:
            if cam.intrinsics_key:
                K = np.asarray(rows[cam.intrinsics_key], dtype=np.float64).reshape(n, 3, 3)
            else:
                K = np.broadcast_to(np.asarray(cam.fixed_K, dtype=np.float64), (n, 3, 3))
            if cam.extrinsics_key:
                c2w = np.asarray(rows[cam.extrinsics_key], dtype=np.float64).reshape(n, 4, 4)
            else:
                c2w = np.broadcast_to(np.asarray(cam.fixed_c2w, dtype=np.float64), (n, 4, 4))
        return cam.to_pinhole_calibration(K, c2w, (height, width), first_row=start)

    def _decode(self, key: str, rows: dict, depth: bool) -> np.ndarray:
        """Decode `key` for the rows, one in-order pass per episode segment."""
        episodes = rows["episode_index"]
        depth_info = (self.meta.features[key].get("info") or {}) if depth else None
        parts = []
        for run in _runs(episodes):
            path, start = episode_video(self.root, self.meta, int(episodes[run.start]), key)
            parts.append(decode_episode_frames(path, start, rows["timestamp"][run], self.video_backend, depth_info))
        return np.ascontiguousarray(np.concatenate(parts))


def _runs(values: np.ndarray) -> list[slice]:
    """Slices of consecutive equal values."""
    edges = np.flatnonzero(np.diff(values)) + 1
    bounds = [0, *edges.tolist(), len(values)]
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]

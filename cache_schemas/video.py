"""Decode one episode's frames of a LeRobot video feature: the one frame lookup that the pipeline
(building a cache) and the trainer (for a cache without rgb) both use.

A frame lives at the episode's `from_timestamp` in its video file plus the row's `timestamp`
(FACTS.md); lerobot's `decode_video_frames` seeks once and decodes forward in order.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cache_schemas.errors import DatasetError

TOLERANCE_S = 1e-4  # LeRobotDataset's default frame-timestamp tolerance


def episode_video(root: Path, meta, episode: int, key: str) -> tuple[Path, float]:
    """(video file, the episode's start time in it) of feature `key`; `meta` is lerobot's
    LeRobotDatasetMetadata."""
    if key not in meta.video_keys:
        raise DatasetError(f"'{key}' is not a video feature of {root}")
    path = Path(root) / meta.get_video_file_path(int(episode), key)
    return path, float(meta.episodes[int(episode)][f"videos/{key}/from_timestamp"])


def decode_episode_frames(path: Path, start: float, timestamps: np.ndarray, backend: str = "pyav", depth_info: dict | None = None) -> np.ndarray:
    """Frames at `timestamps` (seconds into the episode) of one episode's video.

    RGB: (n, H, W, 3) uint8. Depth (`depth_info` = the feature's `info`): (n, H, W) float32 metres,
    NaN where the quantiser's end codes say "no depth" (the far clip or a hole), never a surface at
    exactly that distance.
    """
    from lerobot.configs.video import DEPTH_QMAX, DepthEncoderConfig
    from lerobot.datasets.depth_utils import dequantize_depth
    from lerobot.datasets.video_utils import decode_video_frames

    ts = [start + float(t) for t in timestamps]
    is_depth = depth_info is not None
    try:
        frames = decode_video_frames(path, ts, TOLERANCE_S, backend, return_uint8=not is_depth, is_depth=is_depth)
    except Exception as exc:  # noqa: BLE001 -- any decoder failure becomes one line for the user
        text = str(exc).strip()
        raise DatasetError(f"cannot decode {path}: {type(exc).__name__}: {text.splitlines()[0] if text else ''}") from None
    if frames.shape[0] != len(ts):
        raise DatasetError(f"{path}: decoded {frames.shape[0]} frames, expected {len(ts)}")
    if not is_depth:
        return frames.numpy().transpose(0, 2, 3, 1)
    enc = DepthEncoderConfig.from_video_info(depth_info)
    metres = dequantize_depth(frames, depth_min=enc.depth_min, depth_max=enc.depth_max, shift=enc.shift, use_log=enc.use_log, output_unit="m")
    depth = metres.numpy()[:, 0].astype(np.float32)
    codes = frames.numpy()[:, 0]
    depth[(codes <= 0) | (codes >= DEPTH_QMAX)] = np.nan
    return depth

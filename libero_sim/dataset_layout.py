"""The LeRobot v3 layout of a LIBERO dataset, as the recorder and the demonstration replay write it:
its features (per camera RGB, depth and flat per-frame calibration, then state and action), one
frame of it from the simulator's cameras and robot state, and a new dataset written so that an
interrupted write never looks finished.

Images and depth are pinhole-upright; per-frame K and camera-to-world follow the camera contract, so
a reader needs no flip for this layout (stored_from_pinhole = none). The feature keys are the ones
`cache_schemas.profiles` reads back (`recorder_profile`), defined there once.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cache_schemas.errors import DatasetError
from cache_schemas.profiles import (
    ACTION_KEY,
    RECORDER_DEPTH_KEY,
    RECORDER_EXTRINSICS_KEY,
    RECORDER_INTRINSICS_KEY,
    RECORDER_RGB_KEY,
    STATE_KEY,
)
from libero_sim import simulator

if TYPE_CHECKING:
    from lerobot.configs.video import DepthEncoderConfig
    from lerobot.datasets import LeRobotDataset

FPS = simulator.CONTROL_FREQ_HZ  # one frame per control step
# LeRobot's lossless HEVC depth encoding (libx265 through PyAV) muxes a 1- or 2-frame video with a
# garbage decode timestamp and fails ("pts (0) < dts (...)"), 14 of 20 tries here; 3 frames never did.
MIN_EPISODE_FRAMES = 3


def dataset_features(size: int) -> dict[str, dict]:
    """The LeRobot features of a LIBERO dataset at `size` px (keys are the dataset contract of this source)."""
    features: dict[str, dict] = {}
    for camera in simulator.CAMERAS:
        features[RECORDER_RGB_KEY.format(camera=camera)] = {
            "dtype": "video",
            "shape": (size, size, 3),
            "names": ["height", "width", "channels"],
        }
        features[RECORDER_DEPTH_KEY.format(camera=camera)] = {
            "dtype": "video",
            "shape": (size, size, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},  # LeRobot 0.6.1: 12-bit log-quantised lossless HEVC
        }
        # Flat vectors: LeRobot's stats reject 2-D per-frame features, and a key containing
        # "image" would be taken for an image.
        features[RECORDER_INTRINSICS_KEY.format(camera=camera)] = {"dtype": "float32", "shape": (9,), "names": None}
        features[RECORDER_EXTRINSICS_KEY.format(camera=camera)] = {"dtype": "float32", "shape": (16,), "names": None}
    features[STATE_KEY] = {"dtype": "float32", "shape": (simulator.STATE_DIM,), "names": None}
    features[ACTION_KEY] = {"dtype": "float32", "shape": (simulator.ACTION_DIM,), "names": None}
    return features


def dataset_frame(frames: dict[str, simulator.CameraFrame], state: np.ndarray, action: np.ndarray, task: str) -> dict[str, object]:
    """One `add_frame` dict from the cameras and robot state of a step and the action taken."""
    frame: dict[str, object] = {}
    for camera, view in frames.items():
        frame[RECORDER_RGB_KEY.format(camera=camera)] = view.rgb
        frame[RECORDER_DEPTH_KEY.format(camera=camera)] = view.depth[..., None]  # float32 metres
        frame[RECORDER_INTRINSICS_KEY.format(camera=camera)] = view.K.astype(np.float32).reshape(9)
        frame[RECORDER_EXTRINSICS_KEY.format(camera=camera)] = view.c2w.astype(np.float32).reshape(16)
    frame[STATE_KEY] = np.asarray(state, dtype=np.float32)
    frame[ACTION_KEY] = np.asarray(action, dtype=np.float32)
    frame["task"] = task  # not a feature: LeRobot's add_frame takes the instruction under this name
    return frame


def quiet_encoders() -> DepthEncoderConfig:
    """FFmpeg, x265 and SVT-AV1 report every file they encode or remux on stderr, burying the
    progress bars: errors only from here on, and the depth encoder's config that says so to x265.
    Both FFmpeg levels: PyAV's callback filters by its own, and LeRobot restores FFmpeg's default
    callback after each encode, which then prints at FFmpeg's level (INFO unless set)."""
    import av.logging
    from lerobot.configs.video import DepthEncoderConfig

    av.logging.set_level(av.logging.ERROR)
    av.logging.set_libav_level(av.logging.ERROR)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only
    depth_encoder = DepthEncoderConfig()
    depth_encoder.extra_options["x265-params"] += ":log-level=error"
    return depth_encoder


@contextlib.contextmanager
def partial_dataset(root: Path, repo_id: str, size: int) -> Iterator[LeRobotDataset]:
    """A LeRobot dataset written under `<root>.partial` and renamed to `root` once finalized, so an
    interrupted recording never leaves a folder that looks finished."""
    from datasets import disable_progress_bars
    from lerobot.datasets import LeRobotDataset

    depth_encoder = quiet_encoders()
    disable_progress_bars()  # Hugging Face datasets draws a bar for every episode it writes
    root = Path(root)
    if root.exists():
        raise DatasetError(f"{root} exists; a dataset is only written to a new folder (delete it or choose another)")
    partial = root.with_name(root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)  # left by an interrupted run; never resumed
    root.parent.mkdir(parents=True, exist_ok=True)
    dataset = LeRobotDataset.create(
        repo_id, FPS, dataset_features(size), root=partial, use_videos=True, video_backend="pyav", depth_encoder=depth_encoder
    )
    yield dataset
    dataset.finalize()
    partial.rename(root)

"""Replicas of the public LIBERO datasets' layouts, made from a recording of our own (LeRobot's own
writer), so that what the built-in profiles recover can be checked against the simulator's truth.

A replica stores what the public datasets store and nothing else: each camera's frame as their
producers write it, `raw[::-1, ::-1]` of the render (raw = the pinhole view upside down, rows
bottom-up), the 8-dim state (eef position, quat2axisangle of the eef quaternion, the two finger
joints: our recorder builds it with the same calls), the action, the instruction as the task, and no
calibration. With `with_depth` it also keeps the simulator's depth, stored like the frames, for the
one test that needs ground-truth targets.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

# The public layouts: our camera name -> their feature key; plus their state and action keys.
LAYOUTS = {
    "libero_hub": {
        "agentview": "observation.images.image",
        "wrist": "observation.images.image2",
        "state": "observation.state",
        "action": "action",
    },
    "libero_openpi": {"agentview": "image", "wrist": "wrist_image", "state": "state", "action": "actions"},
}
# Depth keys of a replica that keeps depth (not in any public dataset). No "image" in them: LeRobot's
# stats check takes any key containing "image" for an image (docs/design.md, "Facts the code relies on").
DEPTH_KEYS = {"agentview": "observation.depth.agentview", "wrist": "observation.depth.wrist"}
CAMERAS = ("agentview", "wrist")


def stored_as_published(pinhole: np.ndarray) -> np.ndarray:
    """The public datasets' frame of a camera, from its upright pinhole view."""
    raw = pinhole[::-1]  # robosuite renders bottom-up (libero_sim.simulator.pinhole_from_raw)
    return np.ascontiguousarray(raw[::-1, ::-1])


def write_replica(
    recording: Path, root: Path, layout: str, with_depth: bool = False, frames_per_episode: int | None = None, task: str | None = None
) -> Path:
    """A replica of `layout` at `root` from a recorder-layout `recording` (every episode, or its
    first `frames_per_episode` frames; `task` replaces the instruction, for bad-input tests)."""
    from lerobot.datasets import LeRobotDataset

    from libero_sim.dataset_layout import quiet_encoders
    from pipeline.datasets import resolve_dataset
    from pipeline.sources.lerobot_source import LeRobotSource

    keys = LAYOUTS[layout]
    source_root, profile = resolve_dataset(str(recording))
    source = LeRobotSource(source_root, profile)
    cols = source.dataset.hf_dataset.with_format("numpy").select_columns(["episode_index", "task_index", "observation.state", "action"])[:]
    tasks = {int(i): str(t) for t, i in zip(source.meta.tasks.index, source.meta.tasks["task_index"], strict=True)}
    size = tuple(source.meta.features["observation.images.agentview"]["shape"][:2])

    features = {keys[c]: {"dtype": "video", "shape": (*size, 3), "names": ["height", "width", "channels"]} for c in CAMERAS}
    if with_depth:
        for c in CAMERAS:
            features[DEPTH_KEYS[c]] = {
                "dtype": "video",
                "shape": (*size, 1),
                "names": ["height", "width", "channels"],
                "info": {"is_depth_map": True},
            }
    features[keys["state"]] = {"dtype": "float32", "shape": (8,), "names": None}
    features[keys["action"]] = {"dtype": "float32", "shape": (7,), "names": None}

    depth_encoder = quiet_encoders()
    out = LeRobotDataset.create(
        f"replica/{layout}", source.fps, features, root=root, use_videos=True, video_backend="pyav", depth_encoder=depth_encoder
    )
    episode_index = cols["episode_index"]
    for ep in np.unique(episode_index).tolist():
        rows = np.flatnonzero(episode_index == ep)
        if frames_per_episode is not None:
            rows = rows[:frames_per_episode]
        batch = source.read(int(rows[0]), int(rows[-1]) + 1, with_depth=with_depth)
        for i, row in enumerate(rows.tolist()):
            frame: dict = {
                keys["state"]: cols["observation.state"][row].astype(np.float32),
                keys["action"]: cols["action"][row].astype(np.float32),
                "task": task or tasks[int(cols["task_index"][row])],
            }
            for c in CAMERAS:
                frame[keys[c]] = stored_as_published(batch.cameras[c].rgb[i])
                if with_depth:
                    frame[DEPTH_KEYS[c]] = stored_as_published(batch.cameras[c].depth[i])[..., None]
            out.add_frame(frame)
        out.save_episode()
    out.finalize()
    return root


def profile_with_depth(builtin: str, path: Path) -> Path:
    """A profile file: the built-in profile plus the replica's depth keys (for simulator-depth targets)."""
    from cache_schemas.profiles import builtin_folder

    data = json.loads((builtin_folder() / f"{builtin}.json").read_text())
    for cam in data["cameras"]:
        cam["depth_key"] = DEPTH_KEYS[cam["name"]]
    path.write_text(json.dumps(data))
    return path

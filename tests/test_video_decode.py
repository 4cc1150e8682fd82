"""The build's PyAV decoder gives exactly the frames lerobot's own decode path gives (RGB and
depth), for whole episodes and for scattered timestamps of a LeRobot-written dataset."""

from __future__ import annotations

import numpy as np
import pytest

from cache_schemas.video import decode_episode_frames, episode_video


@pytest.fixture(scope="module")
def dataset(long_dataset):
    from lerobot.datasets import LeRobotDataset

    root, _ = long_dataset
    ds = LeRobotDataset("local/dataset", root=root, download_videos=False)
    return root, ds.meta, ds.hf_dataset.with_format("numpy")


@pytest.mark.parametrize(
    "key", ["observation.images.front", "observation.depth.front", "observation.images.side", "observation.depth.side"]
)
@pytest.mark.parametrize("rows", ["whole episode", "scattered"])
def test_pyav_frames_equal_lerobots(dataset, key, rows):
    root, meta, columns = dataset
    depth_info = meta.features[key].get("info") if "depth" in key else None
    for episode in range(meta.total_episodes):
        timestamps = columns["timestamp"][columns["episode_index"][:] == episode]
        if rows == "scattered":
            timestamps = timestamps[[1, 2, 7, 13, len(timestamps) - 1]]
        path, start = episode_video(root, meta, episode, key)
        ours = decode_episode_frames(path, start, timestamps, "pyav", depth_info)
        theirs = decode_episode_frames(path, start, timestamps, "lerobot:pyav", depth_info)
        assert ours.shape == theirs.shape and ours.dtype == theirs.dtype
        assert np.array_equal(ours, theirs, equal_nan=True), (key, episode)
        # Not vacuous: the frames differ over time, so picking a wrong one would show.
        assert not np.array_equal(ours[0], ours[-1], equal_nan=True)

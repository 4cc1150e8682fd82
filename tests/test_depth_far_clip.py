"""Depth at LeRobot's far clip: the quantiser's top code means "at or beyond depth_max", not a
surface there. Decoded, it is NaN; in a sim_depth cache it is gated off. The dataset is the analytic
scene written by LeRobot's own writer, with bands of depth at, beyond and just short of the clip."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from support.synthetic_scene import default_cameras, profile_json, render, write_lerobot_dataset

from cache_schemas.camera import ImageTransform, nearest_indices
from cache_schemas.format import RESOLUTION, open_cache
from cache_schemas.gate import gate_mask
from cache_schemas.video import decode_episode_frames, episode_video

# The suite's usual image size and a few frames: the shapes its other LeRobot-written datasets encode reliably.
SIZE, FRAMES, FPS = 128, 4, 10


def far_clip() -> float:
    from lerobot.configs.video import DEFAULT_DEPTH_MAX

    return DEFAULT_DEPTH_MAX


def with_far_bands(depth: np.ndarray) -> np.ndarray:
    """Left quarter exactly at the far clip, right quarter three times beyond it, the top quarter
    between them 3% short of it (a real surface, the top code's neighbour)."""
    q = SIZE // 4
    depth = depth.copy()
    depth[:, :q] = far_clip()
    depth[:, 3 * q :] = 3 * far_clip()
    depth[:q, q : 3 * q] = 0.97 * far_clip()
    return depth


def expected_depth(frame: int) -> list[np.ndarray]:
    """The pinhole depth of each camera of episode 0's frame, as written (before quantisation)."""
    return [with_far_bands(render(cam)[1]) for cam in default_cameras(SIZE, t=frame / FRAMES)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    base = tmp_path_factory.mktemp("far_clip")
    root = base / "dataset"
    write_lerobot_dataset(root, ImageTransform.NONE, episodes=1, frames=FRAMES, size=SIZE, fps=FPS, depth_edit=with_far_bands)
    profile = base / "profile.json"
    profile.write_text(json.dumps(profile_json(ImageTransform.NONE, size=SIZE)))
    return root, profile


def test_decoded_depth_at_and_beyond_the_far_clip_is_nan(dataset):
    from lerobot.configs.video import DepthEncoderConfig
    from lerobot.datasets import LeRobotDatasetMetadata

    root, _ = dataset
    meta = LeRobotDatasetMetadata("g3vla/synthetic", root=root)
    for j, cam in enumerate(default_cameras(SIZE)):
        key = f"observation.depth.{cam.name}"
        info = meta.features[key]["info"]
        assert DepthEncoderConfig.from_video_info(info).depth_max == far_clip()  # the clip the bands were made for
        path, start = episode_video(root, meta, 0, key)
        decoded = decode_episode_frames(path, start, np.arange(FRAMES) / FPS, depth_info=info)
        assert decoded.shape == (FRAMES, SIZE, SIZE)
        for f in range(FRAMES):
            written = expected_depth(f)[j]
            q = SIZE // 4
            assert np.isnan(decoded[f][:, :q]).all(), "depth exactly at the far clip decoded as a surface"
            assert np.isnan(decoded[f][:, 3 * q :]).all(), "depth beyond the far clip decoded as a surface"
            np.testing.assert_allclose(decoded[f][:q, q : 3 * q], 0.97 * far_clip(), rtol=3e-3)
            surface = np.isfinite(written) & (written > 0) & (written < far_clip())
            assert np.array_equal(np.isfinite(decoded[f]), surface)
            np.testing.assert_allclose(decoded[f][surface], written[surface], rtol=3e-3)


@pytest.mark.slow
def test_far_clip_depth_is_gated_off_in_a_sim_depth_cache(dataset, tmp_path):
    from pipeline.cli import main

    root, profile = dataset
    out = tmp_path / "cache"
    result = CliRunner().invoke(
        main,
        [
            "build",
            "--dataset",
            str(root),
            "--profile",
            str(profile),
            "--out",
            str(out),
            "--shard-size",
            "2",
            "--quiet",
            "--executor",
            "serial",
        ],
    )
    assert result.exit_code == 0, result.output
    cache = open_cache(out)
    targets = cache.array("targets")[:].astype(np.float32)
    rows = cols = nearest_indices(SIZE, RESOLUTION)  # the pinhole pixel under each cache pixel
    for f in range(FRAMES):
        for j, written in enumerate(expected_depth(f)):
            at_cache = written[rows][:, cols]
            surface = np.isfinite(at_cache) & (at_cache > 0) & (at_cache < far_clip())
            gate = gate_mask(targets[f, j, 3], cache.attrs["gate_tau"])
            assert np.array_equal(gate, surface), f"frame {f} camera {j}: {int((gate & ~surface).sum())} far-clip pixels kept"
            np.testing.assert_allclose(targets[f, j, 2][surface], np.log(at_cache[surface]), atol=5e-3)

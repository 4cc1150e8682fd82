"""Building a cache end to end through the CLI, on a LeRobot dataset written by LeRobot's own writer
(the analytic scene, stored rotated by 180 degrees so the profile's transform is exercised)."""

from __future__ import annotations

import numpy as np
import pytest
from support.cli import run_cli
from support.synthetic_scene import SPHERE_CENTRE

from cache_schemas.camera import ImageTransform, project
from cache_schemas.format import open_cache
from cache_schemas.gate import gate_mask
from diagnostics.consistency import cross_view_agreement

# The tests that build, record or run the simulator are slow; one pytest-xdist worker
# runs the whole module, so its module fixtures are made once.
pytestmark = pytest.mark.xdist_group("test_build")

T = ImageTransform


@pytest.fixture(scope="module")
def built(synthetic_dataset, tmp_path_factory):
    root, profile = synthetic_dataset(T.ROT180)
    out = tmp_path_factory.mktemp("build") / "cache"
    proc = run_cli("build", "--dataset", root, "--profile", profile, "--out", out, "--shard-size", "4", "--quiet")
    return root, out, proc


@pytest.mark.slow
def test_build_prints_cache_path_last_and_audits(built):
    _, out, proc = built
    assert proc.stdout.strip().splitlines()[-1] == str(out)
    assert "complete   yes" in proc.stderr


@pytest.mark.slow
def test_rows_align_with_the_dataset_global_index(built):
    from lerobot.datasets import LeRobotDataset

    root, out, _ = built
    cache = open_cache(out)
    ds = LeRobotDataset("local/dataset", root=root, download_videos=False).hf_dataset.with_format("numpy")
    assert cache.num_frames == len(ds) == 12
    np.testing.assert_array_equal(cache.array("episode_index")[:], ds["episode_index"][:])
    np.testing.assert_array_equal(cache.array("frame_index")[:], ds["frame_index"][:])
    assert cache.attrs["conventions"]["cameras"]["front"]["cache_from_pinhole"] == "rot180"


@pytest.mark.slow
def test_cached_views_agree_across_cameras(built):
    _, out, _ = built
    cache = open_cache(out)
    tau = cache.attrs["gate_tau"]
    for row in range(cache.num_frames):
        t = cache.array("targets")[row].astype(np.float32)
        K, c2w = cache.array("K")[row], cache.array("c2w")[row]
        gate = gate_mask(t[:, 3], tau)
        for a, b in ((0, 1), (1, 0)):
            agreement = cross_view_agreement(t[a], gate[a], c2w[a], t[b], gate[b], K[b], c2w[b])
            assert agreement.consistent, (row, a, b, agreement)


@pytest.mark.slow
def test_sphere_projects_onto_itself_in_cached_rgb(built):
    _, out, _ = built
    cache = open_cache(out)
    rgb = cache.array("rgb")[0, 0].transpose(1, 2, 0)  # front camera, frame 0
    red = (rgb[..., 0] > 60) & (rgb[..., 1] < 0.5 * rgb[..., 0])
    rows, cols = np.nonzero(red)
    uv, _ = project(cache.array("K")[0, 0], cache.array("c2w")[0, 0], SPHERE_CENTRE[None])
    assert np.linalg.norm(uv[0] - [cols.mean() + 0.5, rows.mean() + 0.5]) < 2.0
    assert np.linalg.det(cache.array("c2w")[0, 0, :3, :3]) > 0  # rot180 keeps handedness


@pytest.mark.slow
def test_cache_size_is_within_a_quarter_of_float32_targets(built):
    _, out, _ = built
    cache = open_cache(out)
    stored = sum(f.stat().st_size for f in (out / "targets").rglob("*") if f.is_file())
    raw = cache.num_frames * len(cache.cameras) * 4 * 224 * 224 * 4
    assert stored / raw < 0.25, stored / raw


@pytest.mark.slow
def test_reader_returns_a_frame_by_global_index(built):
    from cache_schemas.reader import CacheReader

    _, out, _ = built
    cache = open_cache(out)
    reader = CacheReader(out)
    assert len(reader) == cache.num_frames
    frame = reader[7]
    assert (frame.episode_index, frame.frame_index) == (int(cache.array("episode_index")[7]), int(cache.array("frame_index")[7]))
    np.testing.assert_array_equal(frame.targets, cache.array("targets")[7].astype(np.float32))
    np.testing.assert_array_equal(frame.rgb, cache.array("rgb")[7])
    np.testing.assert_array_equal(frame.K, cache.array("K")[7])
    with pytest.raises(IndexError):
        reader[cache.num_frames]

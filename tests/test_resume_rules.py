"""What a rerun of `g3vla-cache build` over an existing cache does: it builds exactly the shards not
done (also when the done ones have gaps, as an interrupted Ray build leaves them), byte-identical to
an uninterrupted build; it refuses a cache started by a different build or from other features of
the dataset; and a frame count that is not a multiple of the shard size loses no frame.

The dataset has 10 frames and the shards 3 frames, so the last shard holds one frame (10 / 3 rounds
to 3 either way, so a shard count rounded down or to nearest shows)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner
from support.builds import cache_digest
from support.cli import assert_one_line_error

from cache_schemas.camera import ImageTransform
from cache_schemas.format import open_cache
from cache_schemas.gate import gate_mask
from pipeline.cli import main

SHARD_SIZE = 3
NUM_FRAMES = 10
NUM_SHARDS = 4


@pytest.fixture(scope="module")
def dataset(synthetic_dataset):
    return synthetic_dataset(ImageTransform.ROT180, episodes=2, frames=5)


def build(dataset_root: Path, profile: Path, out: Path, *extra: str) -> tuple[int, str]:
    args = [
        "build",
        "--dataset",
        str(dataset_root),
        "--profile",
        str(profile),
        "--out",
        str(out),
        "--shard-size",
        str(SHARD_SIZE),
        "--quiet",
        "--executor",
        "serial",
        *extra,
    ]
    result = CliRunner().invoke(main, args)
    return result.exit_code, result.stderr


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory):
    """An uninterrupted build and its digest."""
    out = tmp_path_factory.mktemp("resume_rules") / "cache"
    code, stderr = build(*dataset, out)
    assert code == 0, stderr
    return out, cache_digest(out)


def copy_of(reference, tmp_path) -> Path:
    return Path(shutil.copytree(reference[0], tmp_path / "cache"))


def profile_with(tmp_path: Path, profile: Path, camera: int, **changes) -> Path:
    data = json.loads(profile.read_text())
    data["cameras"][camera].update(changes)
    path = tmp_path / "changed_profile.json"
    path.write_text(json.dumps(data))
    return path


def shard_files(cache: Path, shard: int) -> list[Path]:
    """Every stored object of shard `shard`, all arrays (the done mark included)."""
    files = []
    for meta in sorted(cache.glob("*/zarr.json")):
        arr = zarr.open_array(zarr.storage.LocalStore(meta.parent), mode="r")
        files.append(meta.parent / arr.metadata.encode_chunk_key((shard,) + (0,) * (arr.ndim - 1)))
    return files


@pytest.mark.slow
def test_every_frame_is_built_when_the_frame_count_is_not_a_multiple_of_the_shard_size(dataset, reference):
    from lerobot.datasets import LeRobotDataset

    cache = open_cache(reference[0])
    assert cache.num_frames == NUM_FRAMES and cache.num_shards == NUM_SHARDS
    assert cache.done_mask().tolist() == [True] * NUM_SHARDS
    assert cache.shard_bounds(NUM_SHARDS - 1) == (9, 10)
    ds = LeRobotDataset("local/dataset", root=dataset[0], download_videos=False).hf_dataset.with_format("numpy")
    np.testing.assert_array_equal(cache.array("episode_index")[:], ds["episode_index"][:])
    np.testing.assert_array_equal(cache.array("frame_index")[:], ds["frame_index"][:])
    assert cache.array("frame_index")[9] == 4 and cache.array("episode_index")[9] == 1  # the last frame, not the fill value
    assert cache.array("valid")[:].all()
    last = cache.array("targets")[9].astype(np.float32)
    assert gate_mask(last[:, 3], cache.attrs["gate_tau"]).mean() > 0.5
    np.testing.assert_array_equal(cache.array("K")[9], cache.array("K")[8])  # fixed cameras: the last row's K is a real one


def test_rerun_over_done_shards_with_gaps_builds_exactly_the_missing_ones(dataset, reference, tmp_path):
    """Shards 0 and 2 not done (0 deleted, 2 garbled), 1 and 3 done: the rerun rebuilds 0 and 2 and
    leaves the done shards' files untouched."""
    out = copy_of(reference, tmp_path)
    done = zarr.open_array(zarr.storage.LocalStore(out / "shard_done"), mode="r+")
    done[0] = 0
    done[2] = 0
    for f in shard_files(out, 0):
        f.unlink(missing_ok=True)
    for f in shard_files(out, 2):
        if f.relative_to(out).parts[0] != "shard_done":
            f.write_bytes(bytes(f.stat().st_size))  # same size, every byte zero
    kept = {f: (f.stat().st_ino, f.stat().st_mtime_ns) for s in (1, 3) for f in shard_files(out, s)}
    assert open_cache(out, require_complete=False).done_mask().tolist() == [False, True, False, True]

    code, stderr = build(*dataset, out)
    assert code == 0, stderr
    assert "resuming" in stderr and "2 of 4" in stderr
    assert cache_digest(out) == reference[1]
    assert {f: (f.stat().st_ino, f.stat().st_mtime_ns) for f in kept} == kept, "a shard that was done was rebuilt"


@pytest.mark.parametrize(
    ("camera", "key", "other"),
    [
        (0, "rgb_key", "observation.images.side"),
        (0, "depth_key", "observation.depth.side"),
        (1, "intrinsics_key", "observation.calib.front.intrinsics"),
        (1, "extrinsics_key", "observation.calib.front.extrinsics"),
    ],
)
def test_resume_with_a_camera_on_another_feature_is_refused(dataset, reference, tmp_path, camera, key, other):
    """Same dataset, same camera names, but one camera reads another feature: not the data the
    cache was built from."""
    out = copy_of(reference, tmp_path)
    profile = profile_with(tmp_path, dataset[1], camera, **{key: other})
    assert_one_line_error(*build(dataset[0], profile, out), "built from another dataset")
    assert cache_digest(out) == reference[1]


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--output-transform", "flip_x"], "output transform"),
        (["--shard-size", "4"], "shard size"),
        (["--no-rgb"], "rgb"),
        (["--teacher", "pi3x", "--random-init", "--teacher-size", "tiny"], "teacher"),
    ],
    ids=["output-transform", "shard-size", "no-rgb", "teacher"],
)
def test_resume_by_a_different_build_is_refused(dataset, reference, tmp_path, extra, needle):
    out = copy_of(reference, tmp_path)
    assert_one_line_error(*build(*dataset, out, *extra), "started by a different build", needle)
    assert cache_digest(out) == reference[1]


def test_resume_with_renamed_cameras_is_refused(dataset, reference, tmp_path):
    """The same features under another camera name (the fingerprint agrees, the layout does not)."""
    out = copy_of(reference, tmp_path)
    profile = profile_with(tmp_path, dataset[1], 1, name="left")
    assert_one_line_error(*build(dataset[0], profile, out), "started by a different build", "cameras")
    assert cache_digest(out) == reference[1]

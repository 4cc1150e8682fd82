"""The build lock from before the cache exists: first builds started together into one --out, what
failed creations left behind, and a folder that cannot be written."""

from __future__ import annotations

import shutil
import subprocess

import pytest
import zarr
from click.testing import CliRunner
from support.builds import build_cache
from support.cli import CLI, REPO, assert_one_line_error

from cache_schemas.camera import ImageTransform
from cache_schemas.format import open_cache
from pipeline.cli import main


@pytest.fixture(scope="module")
def dataset(synthetic_dataset):
    return synthetic_dataset(ImageTransform.ROT180)


@pytest.mark.slow
def test_three_first_builds_started_together(tmp_path, dataset):
    """One builds, the others are refused with one line or find the cache finished; never a
    traceback, never a skeleton, and the cache is complete and verified."""
    out = tmp_path / "cache"
    args = [
        *CLI,
        "build",
        "--dataset",
        str(dataset[0]),
        "--profile",
        str(dataset[1]),
        "--out",
        str(out),
        "--quiet",
        "--executor",
        "serial",
        "--shard-size",
        "4",
    ]
    procs = [subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(3)]
    results = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    assert any(code == 0 for code, _ in results), results
    for code, stderr in results:
        assert "Traceback" not in stderr, stderr
        if code != 0:
            assert_one_line_error(code, stderr, "another build is running on")
    assert open_cache(out).is_complete()
    assert not list(tmp_path.glob("cache.creating*"))
    verify = CliRunner().invoke(main, ["verify", str(out), "--quiet"])
    assert verify.exit_code == 0, verify.output


def _skeleton_without_targets(tmp_path, dataset, done: bool):
    """What a raced creation of older versions left: the arrays of a cache minus 'targets', with
    (or without) a shard marked done."""
    out = tmp_path / "cache"
    build_cache(dataset[0], out, dataset[1])
    shutil.rmtree(out / "targets")
    marks = zarr.open_array(zarr.storage.LocalStore(out / "shard_done"), mode="r+")
    marks[:] = 0
    if done:
        marks[0] = 1
    return out


@pytest.mark.slow
def test_a_failed_creations_skeleton_is_replaced(tmp_path, dataset):
    out = _skeleton_without_targets(tmp_path, dataset, done=False)
    (tmp_path / "cache.creating").mkdir()  # an older version's staging folder
    result = CliRunner().invoke(
        main,
        [
            "build",
            "--dataset",
            str(dataset[0]),
            "--profile",
            str(dataset[1]),
            "--out",
            str(out),
            "--quiet",
            "--executor",
            "serial",
            "--shard-size",
            "4",
        ],
    )
    assert result.exit_code == 0, result.stderr
    assert "removing" in result.stderr and "whose creation failed" in result.stderr
    assert open_cache(out).is_complete() and not (tmp_path / "cache.creating").exists()


def test_a_damaged_cache_with_written_shards_is_not_removed(tmp_path, dataset):
    """A cache with a shard done holds work: a missing array there is an error, never a deletion."""
    out = _skeleton_without_targets(tmp_path, dataset, done=True)
    result = CliRunner().invoke(
        main,
        [
            "build",
            "--dataset",
            str(dataset[0]),
            "--profile",
            str(dataset[1]),
            "--out",
            str(out),
            "--quiet",
            "--executor",
            "serial",
            "--shard-size",
            "4",
        ],
    )
    assert_one_line_error(result.exit_code, result.stderr, "targets")
    assert (out / "shard_done").exists()


def test_a_folder_that_cannot_be_written(dataset):
    """sysfs refuses new folders even to root: one line, nothing made."""
    result = CliRunner().invoke(
        main,
        [
            "build",
            "--dataset",
            str(dataset[0]),
            "--profile",
            str(dataset[1]),
            "--out",
            "/sys/g3vla-cache",
            "--quiet",
            "--executor",
            "serial",
        ],
    )
    assert_one_line_error(result.exit_code, result.stderr, "cannot create or lock the cache at /sys/g3vla-cache")

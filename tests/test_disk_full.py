"""A build onto a small file system (a tmpfs of a few MB mounted by the test; needs root): a build
that clearly cannot fit stops after its first shard, a disk that fills up mid-build is one line
naming the shard, the cache and the space; no shard is marked done that is not complete, and a rerun
with space resumes to the bytes of an uninterrupted build. The disk fills between two shards of a
serial build (a step after the write takes the free space), so the outcome needs no timing."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from support.builds import cache_digest
from support.cli import assert_one_line_error, invoke_build

from cache_schemas.errors import CacheError
from cache_schemas.profiles import load_profile
from diagnostics.verify import verify_cache
from pipeline.build import BuildConfig
from pipeline.executors.serial import SerialExecutor
from pipeline.record import ShardRecord
from pipeline.steps import Step


@pytest.fixture()
def small_fs(tmp_path):
    """Factory: a tmpfs of `size` mounted under tmp_path, unmounted afterwards."""
    mounted: list[Path] = []

    def mount(size: str) -> Path:
        where = tmp_path / f"fs{len(mounted)}"
        where.mkdir()
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here (needs root and mount rights): {proc.stderr.strip()}")
        mounted.append(where)
        return where

    yield mount
    for where in mounted:
        subprocess.run(["umount", "-l", str(where)], check=False)


def _done_shards_are_complete(out: Path) -> None:
    report = verify_cache(out, progress=False)
    assert not report["damaged"], report["damaged"]


class FillTheDiskAfter(Step):
    """A step after the write: once `shards` shards are written, takes every free byte of the disk."""

    def __init__(self, config, shards: int, filler: Path):
        super().__init__(config)
        self.shards, self.filler, self.written = shards, filler, 0

    def __call__(self, records: list[ShardRecord]) -> list[ShardRecord]:
        self.written += len(records)
        if self.written == self.shards:
            with open(self.filler, "wb", buffering=0) as f:
                try:
                    while True:
                        f.write(b"\0" * 65536)
                except OSError:
                    pass
        return records


@pytest.mark.slow
def test_a_build_that_cannot_fit_stops_after_its_first_shard(long_dataset, long_reference, small_fs):
    out = small_fs("3M") / "cache"  # the cache takes ~16 MB; one shard ~1 MB
    assert_one_line_error(
        *invoke_build("--dataset", long_dataset[0], "--profile", long_dataset[1], "--out", out, "--shard-size", "4"),
        "not enough disk space",
        str(out),
        "estimated from shard 0",
        "MB free",
    )
    _done_shards_are_complete(out)
    assert verify_cache(out, progress=False)["shards_done"] == 1


@pytest.mark.slow
def test_a_disk_that_fills_up_mid_build(long_dataset, long_reference, small_fs):
    fs = small_fs("24M")  # room for the whole cache: the first shard's space check passes
    out = fs / "cache"
    root, profile = long_dataset
    executor = SerialExecutor(BuildConfig(dataset_root=root, profile=load_profile(profile), out=out, shard_size=4), progress=False)
    executor.steps.append(FillTheDiskAfter(executor.config, 2, fs / "filler"))
    with pytest.raises(CacheError) as failure:
        executor.build()
    message = str(failure.value)
    for needle in ("disk full: shard 2", str(out), "MB free", "unfinished shards need about"):
        assert needle in message, message
    _done_shards_are_complete(out)
    assert verify_cache(out, progress=False)["shards_done"] == 2
    (fs / "filler").unlink()
    code, stderr = invoke_build("--dataset", long_dataset[0], "--profile", long_dataset[1], "--out", out, "--shard-size", "4")
    assert code == 0 and "resuming: 2 of 15" in stderr, stderr
    assert cache_digest(out) == long_reference[1]

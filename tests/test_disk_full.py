"""A build onto a small file system (a tmpfs of a few MB mounted by the test; needs root): a build
that clearly cannot fit stops after its first shard, a disk that fills up mid-build is one line
naming the shard, the cache and the space; no shard is marked done that is not complete, and a rerun
with space resumes to the bytes of an uninterrupted build."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from conftest import assert_one_line_error, cache_digest, run_cli, start_build, wait_for_done_shards

from diagnostics.verify import verify_cache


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


def _build(dataset, out: Path, check: bool = True):
    root, profile = dataset
    return run_cli("build", "--dataset", root, "--profile", profile, "--out", out, "--shard-size", "4", "--quiet", check=check)


def _done_shards_are_complete(out: Path) -> None:
    report = verify_cache(out, progress=False)
    assert not report["damaged"], report["damaged"]


def test_a_build_that_cannot_fit_stops_after_its_first_shard(long_dataset, long_reference, small_fs):
    out = small_fs("3M") / "cache"  # the cache takes ~16 MB; one shard ~1 MB
    proc = _build(long_dataset, out, check=False)
    assert_one_line_error(proc.returncode, proc.stderr, "not enough disk space", str(out), "estimated from shard 0", "MB free")
    _done_shards_are_complete(out)
    assert verify_cache(out, progress=False)["shards_done"] == 1


def test_a_disk_that_fills_up_mid_build(long_dataset, long_reference, small_fs):
    fs = small_fs("24M")
    out = fs / "cache"
    proc = start_build(*long_dataset, out)
    wait_for_done_shards(out, proc, at_least=2)  # the first shard's space check has passed
    filler = fs / "filler"
    with open(filler, "wb", buffering=0) as f:  # take every free byte
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError:
            pass
    _, stderr = proc.communicate(timeout=300)
    if proc.returncode == 0:
        pytest.skip("the build finished before the disk filled up")
    assert_one_line_error(proc.returncode, stderr.decode(), "disk full: shard", str(out), "MB free", "unfinished shards need about")
    _done_shards_are_complete(out)
    report = verify_cache(out, progress=False)
    assert 2 <= report["shards_done"] < 15
    filler.unlink()
    rerun = _build(long_dataset, out)
    assert "resuming" in rerun.stderr
    assert cache_digest(out) == long_reference[1]

"""Interrupted builds: SIGKILL part-way, rerun, and the cache equals an uninterrupted build byte for
byte; a shard marked done is never one with bad content; no stage process outlives a killed build;
a second concurrent build is refused."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
from support.builds import build_cache, cache_digest, frozen_stage_processes, outlived, start_build, wait_for_done_shards

from cache_schemas.errors import CacheError
from cache_schemas.format import open_cache
from cache_schemas.profiles import load_profile
from pipeline.build import BuildConfig
from pipeline.executors.serial import SerialExecutor
from pipeline.record import ShardRecord
from pipeline.steps import Step


@pytest.fixture(scope="module")
def dataset(long_dataset):
    return long_dataset


@pytest.fixture(scope="module")
def reference(long_reference):
    return long_reference


def _assert_done_shards_are_good(out, ref_digest) -> None:
    """Every shard marked done holds exactly the bytes of the uninterrupted build's shard."""
    cache = open_cache(out, require_complete=False)
    digest = cache_digest(out)
    for s in map(int, cache.done_mask().nonzero()[0]):
        for name in ("targets", "K", "c2w", "rgb", "episode_index", "frame_index", "valid"):
            key = f"{name}/c/{s}" + "/0" * (cache.array(name).ndim - 1)
            assert digest.get(key) == ref_digest.get(key), f"shard {s} marked done but {name} differs"


@pytest.mark.slow
@pytest.mark.parametrize("done_shards", [1, 8])  # of 15: right after the first, and half-way
def test_sigkill_then_rerun_equals_uninterrupted_build(done_shards, dataset, reference, tmp_path):
    root, profile = dataset
    ref_out, ref_digest = reference
    out = tmp_path / "cache"
    proc = start_build(root, profile, out, "--workers", "2")
    wait_for_done_shards(out, proc, at_least=done_shards)
    assert proc.poll() is None, "the build ended before it could be killed"
    # The stage processes are stopped wherever they are (reading, at the teacher, mid-write) while
    # the build is killed, so the kill lands part-way however fast the machine is.
    with frozen_stage_processes(proc.pid) as children:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    alive = outlived(children)  # they die at once
    assert not alive, f"stage processes outlived the killed build: {alive}"
    cache = open_cache(out, require_complete=False)
    assert not cache.is_complete(), "the build finished before it could be killed"
    with pytest.raises(CacheError, match="incomplete"):
        open_cache(out)
    _assert_done_shards_are_good(out, ref_digest)

    assert build_cache(root, out, profile, executor="local", workers=2).resumed_shards >= done_shards
    assert cache_digest(out) == ref_digest


@pytest.mark.slow
def test_sigkill_of_the_process_group_leaves_no_slots_after_the_next_build(dataset, reference, tmp_path):
    """SIGKILL on the whole process group (Python's resource tracker too) leaves the build's
    shared-memory slots and its queues' semaphores in /dev/shm; they are named by the cache, so its
    next build removes them."""
    import os
    import subprocess

    from support.cli import CLI, REPO

    from pipeline.executors.slots import SHARED_MEMORY, slot_prefix

    root, profile = dataset
    out = tmp_path / "cache"
    args = [*CLI, "build", "--dataset", root, "--profile", profile, "--out", out, "--shard-size", "4", "--quiet", "--workers", "2"]
    proc = subprocess.Popen(list(map(str, args)), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    wait_for_done_shards(out, proc, at_least=1)
    assert proc.poll() is None, "the build ended before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()

    def leftovers(kind: str) -> list[Path]:
        return sorted(Path(SHARED_MEMORY).glob(f"{kind}{slot_prefix(out)}-*"))

    assert leftovers("") and leftovers("sem."), "the killed build left no slots or semaphores: nothing to test"
    killed = {*leftovers(""), *leftovers("sem.")}
    assert build_cache(root, out, profile, executor="local", workers=2).resumed_shards >= 1
    # The killed build's names are gone. The next build's own queues may keep theirs until they
    # are collected (forkserver semaphores are unlinked then), so only the killed ones are checked.
    assert not killed & {*leftovers(""), *leftovers("sem.")}
    assert cache_digest(out) == reference[1]


def test_a_rebuild_in_the_same_process_keeps_the_semaphores_of_queues_still_alive(tmp_path):
    """A build that failed in this process can leave its queues alive (its exception's traceback
    holds them), and Python unlinks their semaphores when it collects them: the next build of the
    cache must remove only a dead process's semaphores, or collecting warns FileNotFoundError."""
    import gc
    import multiprocessing as mp
    import subprocess
    import sys

    from pipeline.executors.slots import SHARED_MEMORY, named_semaphores, remove_leftovers, slot_prefix

    prefix = slot_prefix(tmp_path / "cache")
    with named_semaphores(prefix):
        queue = mp.get_context("forkserver").Queue()
    alive = sorted(Path(SHARED_MEMORY).glob(f"sem.{prefix}-sem-*"))
    assert alive, "the queue made no named semaphore: nothing to test"
    # A semaphore named as one by a process that has ended (its pid is not running).
    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    dead = Path(SHARED_MEMORY) / f"sem.{prefix}-sem-{ended.stdout.strip()}-leftover"
    dead.touch()
    assert remove_leftovers(prefix) == [dead.name]
    assert all(path.exists() for path in alive)
    unraisable = []
    hook, sys.unraisablehook = sys.unraisablehook, unraisable.append
    try:
        del queue
        gc.collect()
    finally:
        sys.unraisablehook = hook
    assert not unraisable, unraisable[0].exc_value
    assert not any(path.exists() for path in alive)


class SecondBuildAfterTheFirstShard(Step):
    """A step after the write that, once the first shard is written, starts a second build of
    the same cache while the first still runs (and holds its lock)."""

    def __init__(self, config, dataset):
        super().__init__(config)
        self.dataset, self.refusal = dataset, None

    def __call__(self, records: list[ShardRecord]) -> list[ShardRecord]:
        if self.refusal is None:
            root, profile = self.dataset
            with pytest.raises(CacheError, match="another build is running") as refusal:
                build_cache(root, self.config.out, profile)
            self.refusal = str(refusal.value)
        return records


@pytest.mark.slow
def test_second_build_on_the_same_cache_is_refused(dataset, reference, tmp_path):
    root, profile = dataset
    first = SerialExecutor(
        BuildConfig(dataset_root=root, profile=load_profile(profile), out=tmp_path / "cache", shard_size=4), progress=False
    )
    second = SecondBuildAfterTheFirstShard(first.config, dataset)
    first.steps.append(second)
    first.build()
    assert second.refusal is not None and str(tmp_path / "cache") in second.refusal
    assert open_cache(tmp_path / "cache").is_complete() and cache_digest(tmp_path / "cache") == reference[1]

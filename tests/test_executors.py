"""The stage-process executor: the same bytes as the build's steps run one shard at a time in one
process, for 1 and 2 CPU workers and both teachers; a killed stage process is one clear error, never
a hang, and the rerun completes the cache byte for byte (a SIGKILL of the whole build, in its own
process, is test_resume.py's); the queues bound how far readers run ahead of a stalled teacher."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from pathlib import Path

import numpy as np
import psutil
import pytest
from support.builds import build_cache, cache_digest, done_shards, frozen_stage_processes
from support.threads import torch_threads
from support.waits import wait_until

from cache_schemas.format import open_cache
from pipeline.executors.local import MAX_IN_FLIGHT, StageProcessError
from pipeline.record import ShardRecord

PI3X_TINY = {"random_init": True, "teacher_size": "tiny"}


def serial_build(root: Path, profile: Path, out: Path, teacher: str = "sim_depth", teacher_options: dict | None = None) -> dict[str, str]:
    build_cache(root, out, profile, teacher=teacher, teacher_options=teacher_options)
    return cache_digest(out)


@pytest.fixture(scope="module")
def serial_sim(long_dataset, tmp_path_factory):
    return serial_build(*long_dataset, tmp_path_factory.mktemp("serial") / "cache")


@pytest.fixture(scope="module")
def pi3x_dataset(synthetic_dataset):
    return synthetic_dataset()


@pytest.fixture(scope="module")
def serial_pi3x(pi3x_dataset, tmp_path_factory, torch_default_threads):
    # pi3x's float32 CPU targets change in the last bit with torch's thread count: the reference is
    # made at the count a local build's fresh teacher process runs at, whatever an earlier test in
    # this process (an in-process training run) set.
    out = tmp_path_factory.mktemp("serial_pi3x") / "cache"
    with torch_threads(torch_default_threads):
        return serial_build(*pi3x_dataset, out, "pi3x", PI3X_TINY)


@pytest.mark.slow
def test_the_serial_build_equals_the_reference_build(serial_sim, long_reference):
    assert serial_sim == long_reference[1]


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_sim_depth_equals_the_serial_build(workers, long_dataset, serial_sim, tmp_path):
    root, profile = long_dataset
    build_cache(root, tmp_path / "cache", profile, executor="local", workers=workers)
    assert cache_digest(tmp_path / "cache") == serial_sim


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_pi3x_equals_the_serial_build(workers, pi3x_dataset, serial_pi3x, tmp_path):
    # 16 view-frames per teacher call, 8 per shard: every teacher batch spans two shards.
    root, profile = pi3x_dataset
    build_cache(root, tmp_path / "cache", profile, executor="local", workers=workers, teacher="pi3x", teacher_options=PI3X_TINY)
    assert cache_digest(tmp_path / "cache") == serial_pi3x


def test_the_record_codec_round_trips_every_array():
    rng = np.random.default_rng(0)
    record = ShardRecord(
        3,
        12,
        16,
        index=np.arange(12, 16),
        episode_index=np.zeros(4, np.int64),
        frame_index=np.arange(4),
        rgb=rng.integers(0, 255, (4, 2, 8, 8, 3), dtype=np.uint8),
        K=rng.random((4, 2, 3, 3)),
        c2w=rng.random((4, 2, 4, 4)),
        targets=rng.random((4, 2, 4, 8, 8), dtype=np.float32),
    )
    record.times.read, record.times.frames = 0.25, 4
    back = ShardRecord.from_arrays(record.to_arrays())
    assert (back.shard, back.start, back.stop, back.times) == (3, 12, 16, record.times) and back.depth is None
    for name in ("index", "episode_index", "frame_index", "rgb", "K", "c2w", "targets"):
        np.testing.assert_array_equal(getattr(back, name), getattr(record, name))
    run = record.rows(1, 3)
    assert (run.start, run.stop) == (13, 15)
    np.testing.assert_array_equal(run.rgb, record.rgb[1:3])


class _BuildInAThread(threading.Thread):
    """A build in this process, in a thread, so the test can act on its stage processes."""

    def __init__(self, build):
        super().__init__(daemon=True)
        self.build, self.error = build, None
        self.start()

    def run(self) -> None:
        try:
            self.build()
        except BaseException as exc:  # noqa: BLE001 -- the test looks at it
            self.error = exc

    def ended(self) -> str | None:
        """For `wait_until`: why the build can no longer be waited on, if it ended."""
        return None if self.is_alive() else f"the build ended ({self.error})"


def _stage_process(build: _BuildInAThread, name: str) -> psutil.Process:
    def named() -> psutil.Process | None:
        for child in psutil.Process().children(recursive=True):
            with contextlib.suppress(psutil.NoSuchProcess):
                if child.name() == f"g3vla-{name}":
                    return child
        return None

    return wait_until(named, f"a stage process {name}", build.ended)


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["worker-1", "teacher"])
def test_killed_stage_process_is_one_clear_error_and_the_rerun_completes(victim, long_dataset, serial_sim, tmp_path):
    root, profile = long_dataset
    out = tmp_path / "cache"
    build = _BuildInAThread(lambda: build_cache(root, out, profile, executor="local", workers=2))
    target = _stage_process(build, victim)  # named as it starts, before any shard is done
    wait_until(lambda: done_shards(out), "a done shard", build.ended, step_s=0.005)
    assert build.is_alive(), f"the build ended before a stage process could be killed ({build.error})"
    with frozen_stage_processes(os.getpid()):
        target.send_signal(signal.SIGKILL)
        # The build stops its other stage processes, still frozen, as it finds the dead one: no
        # shard is done after the kill, however the machine schedules the build's thread.
        build.join(timeout=600)  # a hang fails here
    assert isinstance(build.error, StageProcessError), build.error
    message = str(build.error)
    assert f"build stage process {victim} (pid {target.pid}) was killed by SIGKILL" in message and "rerun the build to resume" in message
    assert "\n" not in message  # one line, as `g3vla-cache build` prints it
    assert not open_cache(out, require_complete=False).is_complete()
    assert build_cache(root, out, profile, executor="local", workers=2).resumed_shards >= 1
    assert cache_digest(out) == serial_sim


@pytest.mark.slow
def test_a_stalled_teacher_holds_the_readers_back(long_dataset, tmp_path):
    from benchmarks.standin_teacher import standin_spec
    from cache_schemas.profiles import load_profile
    from pipeline.build import BuildConfig
    from pipeline.executors.local import LocalExecutor

    root, profile = long_dataset
    config = BuildConfig(
        dataset_root=root, profile=load_profile(profile), out=tmp_path / "cache", shard_size=4, teacher=standin_spec(32.0, needs_depth=True)
    )
    # 32 view-frames (four shards) per second: the readers could read all 15 shards long before it is done.
    report = LocalExecutor(config, workers=2, batch_size=8, progress=False).build()
    assert report.num_shards == 15 and report.frames == 60
    assert MAX_IN_FLIGHT == 2
    assert 2 <= report.peak_in_flight <= 4, report.peak_in_flight  # 2 workers, 2 shards each

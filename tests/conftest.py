"""The suite's shared fixtures: the synthetic datasets, a long build's reference digest, and the
test run's one LIBERO recording and its cache. Helpers live in `support/` (tests/support)."""

import json
import os
import pickle
from pathlib import Path

import pytest
from support.builds import build_cache, cache_digest
from support.libero import LIBERO_SIZE, LIBERO_STEPS, LIBERO_SUITES, record_with_frames

from cache_schemas.camera import ImageTransform

# Fixtures that run the LIBERO simulator (once per test run): every test that asks for one is slow.
SIMULATOR_FIXTURES = {"libero_recording", "libero_dataset", "libero_cache"}


_TORCH_DEFAULT_THREADS: list[int] = []


@pytest.fixture(scope="session", autouse=True)
def torch_default_threads() -> int:
    """torch's thread count in a fresh process, read before any test (the trainer's in-process
    runs among them) changes this process's."""
    import torch

    if not _TORCH_DEFAULT_THREADS:
        _TORCH_DEFAULT_THREADS.append(torch.get_num_threads())
    return _TORCH_DEFAULT_THREADS[0]


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if SIMULATOR_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
        # One pytest-xdist worker runs a module (`--dist loadgroup`), unless its test names a group
        # of its own: a module's fixtures (a cache, a reference run) are then made once, not once
        # on each worker that takes one of its tests.
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory):
    """Factory: (dataset root, profile file) of the analytic scene stored under a transform."""
    from support.synthetic_scene import profile_json, write_lerobot_dataset

    made: dict = {}

    def make(stored: ImageTransform = ImageTransform.ROT180, episodes: int = 2, frames: int = 6):
        key = (stored, episodes, frames)
        if key not in made:
            base = tmp_path_factory.mktemp(f"synthetic_{stored.value}_{episodes}x{frames}")
            root = base / "dataset"
            write_lerobot_dataset(root, stored, episodes=episodes, frames=frames)
            profile = base / "profile.json"
            profile.write_text(json.dumps(profile_json(stored)))
            made[key] = (root, profile)
        return made[key]

    return make


@pytest.fixture(scope="session")
def trainer_cache(tmp_path_factory, synthetic_dataset) -> Path:
    """The synthetic dataset's sim_depth cache (stored rot180, with rgb), which the trainer tests share."""
    from support.trainer import synthetic_cache

    return synthetic_cache(tmp_path_factory, synthetic_dataset)


@pytest.fixture(scope="session")
def long_dataset(synthetic_dataset):
    """60 frames, mirrored storage: long enough (15 shards of 4) to interrupt a build part-way."""
    return synthetic_dataset(ImageTransform.FLIP_X, episodes=2, frames=30)


@pytest.fixture(scope="session")
def long_reference(long_dataset, tmp_path_factory):
    """An uninterrupted local build of `long_dataset` and its digest."""
    root, profile = long_dataset
    out = tmp_path_factory.mktemp("reference") / "cache"
    build_cache(root, out, profile)
    return out, cache_digest(out)


@pytest.fixture(scope="session")
def libero_recording(tmp_path_factory) -> tuple[Path, list[dict]]:
    """The recording's dataset root (the recorder's LeRobot v3 layout) and the exact frames it
    handed to LeRobot, in order (spied on the way in). Made by the first pytest-xdist worker that
    asks for it; the others wait for it and read it."""
    from filelock import FileLock

    pytest.importorskip("libero")
    shared = run_folder(tmp_path_factory) / "libero"
    shared.mkdir(exist_ok=True)
    root, frames_file = shared / "dataset", shared / "frames.pickle"
    with FileLock(str(shared / ".lock")):
        if not frames_file.is_file():
            _, frames = record_with_frames(
                root,
                episodes=len(LIBERO_SUITES),
                suites=LIBERO_SUITES,
                max_steps=LIBERO_STEPS,
                size=LIBERO_SIZE,
                seed=0,
                placements="benchmark",
                keep="all",
            )
            frames_file.write_bytes(pickle.dumps(frames))  # the test run's own data, read back by this run only
    return root, pickle.loads(frames_file.read_bytes())


@pytest.fixture(scope="session")
def libero_loaded() -> None:
    """LIBERO and its task lists loaded (the test skipped where LIBERO is not installed)."""
    pytest.importorskip("libero")
    from libero_sim.recording_plan import check_task

    check_task("libero_object", 0)


def run_folder(tmp_path_factory) -> Path:
    """The temporary folder of this test run, shared by its pytest-xdist workers (each has its own
    folder below it)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def libero_dataset(libero_recording) -> Path:
    return libero_recording[0]


@pytest.fixture(scope="session")
def libero_cache(libero_dataset, tmp_path_factory) -> Path:
    """A simulator-depth cache of `libero_dataset`, built by the first pytest-xdist worker that asks
    for it (the others wait for it and read it, as they do the recording)."""
    from filelock import FileLock

    shared = run_folder(tmp_path_factory) / "libero"
    out, done = shared / "cache", shared / "cache.done"
    with FileLock(str(shared / ".cache.lock")):
        if not done.is_file():
            build_cache(libero_dataset, out, shard_size=16)
            done.touch()
    return out

import sys
from pathlib import Path

# Test helpers (synthetic_scene) import as top-level modules.
sys.path.insert(0, str(Path(__file__).parent))

import contextlib
import json
import os
import subprocess
from collections.abc import Iterator

import psutil
import pytest

from cache_schemas.camera import ImageTransform
from cache_schemas.format import BUILD_TIMES_FILE

REPO = Path(__file__).resolve().parent.parent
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


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if SIMULATOR_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
CLI = [sys.executable, "-m", "pipeline.cli"]


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory):
    """Factory: (dataset root, profile file) of the analytic scene stored under a transform."""
    from synthetic_scene import profile_json, write_lerobot_dataset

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


def run_cli(*args: str, check: bool = True, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run `g3vla-cache` as a user would, in a fresh process."""
    proc = subprocess.run([*CLI, *map(str, args)], cwd=REPO, capture_output=True, text=True, env={**os.environ, **(env or {})})
    if check and proc.returncode != 0:
        raise AssertionError(f"g3vla-cache {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def build_cache(dataset: str | Path, out: Path, profile: str | Path | None = None, *, executor: str = "serial", teacher: str = "sim_depth",
                teacher_options: dict | None = None, shard_size: int = 4, output_transform: str = "none", **options):
    """A build in this process, as `g3vla-cache build` makes it (the serial executor unless told),
    for tests where the command line is not what is tested; returns the BuildReport."""
    from pipeline.build import BuildConfig
    from pipeline.datasets import resolve_dataset
    from pipeline.executors import make_executor
    from teacher.registry import TeacherSpec

    root, resolved = resolve_dataset(str(dataset), None if profile is None else str(profile), None)
    config = BuildConfig(dataset_root=root, profile=resolved, out=Path(out), teacher=TeacherSpec(teacher, teacher_options or {}),
                         shard_size=shard_size, output_transform=output_transform)
    return make_executor(executor, config, progress=False, **options).build()


def cache_digest(path: Path) -> dict[str, str]:
    """sha256 of every file of a cache, except the creation time in the root attributes, the build
    lock and the record of build times: two builds of the same data must agree on everything else,
    byte for byte."""
    import hashlib

    digest = {}
    for f in sorted(Path(path).rglob("*")):
        if not f.is_file() or f.name in (".build.lock", BUILD_TIMES_FILE):
            continue
        rel = str(f.relative_to(path))
        data = f.read_bytes()
        if rel == "zarr.json":
            meta = json.loads(data)
            meta["attributes"]["g3vla_cache"].pop("created_at")
            data = json.dumps(meta, sort_keys=True).encode()
        digest[rel] = hashlib.sha256(data).hexdigest()
    return digest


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


def start_build(root: Path, profile: Path, out: Path, *extra: str) -> subprocess.Popen:
    args = [*CLI, "build", "--dataset", root, "--profile", profile, "--out", out, "--shard-size", "4", "--quiet", *extra]
    return subprocess.Popen(list(map(str, args)), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def wait_for_done_shards(out: Path, proc: subprocess.Popen, at_least: int, timeout: float = 180) -> None:
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        done_dir = out / "shard_done" / "c"
        if done_dir.is_dir() and len(list(done_dir.iterdir())) >= at_least:
            return
        time.sleep(0.005)


@contextlib.contextmanager
def frozen(processes: list[psutil.Process]) -> Iterator[list[psutil.Process]]:
    """The processes stopped (SIGSTOP) while the test acts, then continued, so what the test saw
    still holds when it acts, however fast the machine is. Yields those it stopped: one that ended
    since it was listed is left out."""
    stopped = []
    for p in processes:
        with contextlib.suppress(psutil.NoSuchProcess):
            p.suspend()
            stopped.append(p)
    try:
        yield stopped
    finally:
        for p in stopped:
            with contextlib.suppress(psutil.NoSuchProcess):
                p.resume()


def outlived(processes: list[psutil.Process], timeout_s: float) -> list[psutil.Process]:
    """Those of `processes` still running after up to `timeout_s`. A zombie has ended and is not
    counted: it waits only for its reaper, and an orphan's (the system's init) reaps when it will."""
    import time

    def running(p: psutil.Process) -> bool:
        try:
            return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return False

    deadline, left = time.monotonic() + timeout_s, list(processes)
    while left and time.monotonic() < deadline:
        time.sleep(0.05)
        left = [p for p in left if running(p)]
    return [p for p in left if running(p)]


def frozen_stage_processes(build_pid: int):
    """The stage processes of the build in process `build_pid` frozen: on a fast machine an
    unfrozen build of 15 shards can finish between "a shard is done" and the kill."""
    children = [p for p in psutil.Process(build_pid).children(recursive=True) if p.name().startswith("g3vla-")]
    assert children, "no stage process to act on"
    return frozen(children)


def record_with_frames(root: Path, **kwargs) -> tuple[Path, list[dict]]:
    """`record_libero(root, **kwargs)` and the exact frames it handed to LeRobot (spied on the way in)."""
    import numpy as np

    from libero_sim import recorder

    frames: list[dict] = []
    original = recorder.dataset_frame

    def spy(*args, **kw):
        frame = original(*args, **kw)
        frames.append({k: np.array(v) if isinstance(v, np.ndarray) else v for k, v in frame.items()})
        return frame

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(recorder, "dataset_frame", spy)
        out = recorder.record_libero(root, progress=False, **kwargs)
    return out, frames


# The test run's one LIBERO recording: two scripted episodes (libero_object, then libero_spatial)
# from packaged init states (the evaluation tests compare trials with its frames),
# LIBERO_STEPS frames each at the recorder's 256 px, recorded once per session in the real simulator.
LIBERO_SUITES = ("libero_object", "libero_spatial")
LIBERO_STEPS = 50  # enough for the arm to move and the gripper to start closing
LIBERO_SIZE = 256


@pytest.fixture(scope="session")
def libero_recording(tmp_path_factory) -> tuple[Path, list[dict]]:
    """The recording's dataset root (the recorder's LeRobot v3 layout) and the exact frames it
    handed to LeRobot, in order (spied on the way in). Made by the first pytest-xdist worker that
    asks for it; the others wait for it and read it."""
    import pickle

    from filelock import FileLock

    pytest.importorskip("libero")
    shared = run_folder(tmp_path_factory) / "libero"
    shared.mkdir(exist_ok=True)
    root, frames_file = shared / "dataset", shared / "frames.pickle"
    with FileLock(str(shared / ".lock")):
        if not frames_file.is_file():
            _, frames = record_with_frames(root, episodes=len(LIBERO_SUITES), suites=LIBERO_SUITES, max_steps=LIBERO_STEPS, size=LIBERO_SIZE, seed=0,
                                           placements="benchmark", keep="all")
            frames_file.write_bytes(pickle.dumps(frames))  # the test run's own data, read back by this run only
    return root, pickle.loads(frames_file.read_bytes())


@pytest.fixture(scope="session")
def libero_loaded() -> None:
    """LIBERO's task lists loaded before a CliRunner captures stderr: robosuite warns there on its
    first import, which would break a test's one-error-line check."""
    pytest.importorskip("libero")
    from libero_sim.recorder import check_task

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
    """A simulator-depth cache of `libero_dataset`."""
    out = tmp_path_factory.mktemp("libero_cache") / "cache"
    build_cache(libero_dataset, out, shard_size=16)
    return out


def assert_one_line_error(code: int, stderr: str, *needles: str) -> None:
    """A user error: exit status 1 and exactly one `error: ...` line naming the problem."""
    assert code == 1, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    for needle in needles:
        assert needle in lines[0], lines[0]

"""Cache builds for tests: in this process or as a `g3vla-cache build` process, their digests, and
the build's stage processes held still while a test acts on them."""

from __future__ import annotations

import contextlib
import hashlib
import json
import subprocess
from collections.abc import Iterator
from pathlib import Path

import psutil

from cache_schemas.format import BUILD_TIMES_FILE
from support.cli import CLI, REPO
from support.waits import exited, wait_until


def build_cache(
    dataset: str | Path,
    out: Path,
    profile: str | Path | None = None,
    *,
    executor: str = "serial",
    teacher: str = "sim_depth",
    teacher_options: dict | None = None,
    shard_size: int = 4,
    output_transform: str = "none",
    with_rgb: bool = True,
    **options,
):
    """A build in this process, as `g3vla-cache build` makes it (the serial executor unless told),
    for tests where the command line is not what is tested; returns the BuildReport."""
    from pipeline.build import BuildConfig
    from pipeline.datasets import resolve_dataset
    from pipeline.executors import make_executor
    from teacher.registry import TeacherSpec

    root, resolved = resolve_dataset(str(dataset), None if profile is None else str(profile), None)
    config = BuildConfig(
        dataset_root=root,
        profile=resolved,
        out=Path(out),
        teacher=TeacherSpec(teacher, teacher_options or {}),
        shard_size=shard_size,
        output_transform=output_transform,
        with_rgb=with_rgb,
    )
    return make_executor(executor, config, progress=False, **options).build()


def cache_digest(path: Path) -> dict[str, str]:
    """sha256 of every file of a cache, except the creation time in the root attributes, the build
    lock and the record of build times: two builds of the same data must agree on everything else,
    byte for byte."""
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


def start_build(root: Path, profile: Path, out: Path, *extra: str) -> subprocess.Popen:
    args = [*CLI, "build", "--dataset", root, "--profile", profile, "--out", out, "--shard-size", "4", "--quiet", *extra]
    return subprocess.Popen(list(map(str, args)), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def done_shards(out: Path) -> int:
    """How many shards of the cache at `out` are marked done, read from the marks' chunk files.
    zarr writes each one as `<shard>.<uuid>.partial` beside it and renames it into place, so only
    the names that are a shard's number count: a temp file is a mark still being written."""
    done_dir = out / "shard_done" / "c"
    return sum(p.name.isdigit() for p in done_dir.iterdir()) if done_dir.is_dir() else 0


def wait_for_done_shards(out: Path, proc: subprocess.Popen, at_least: int) -> None:
    """Until `at_least` shards of the build in `proc` are done; a build that ends first fails the test."""
    # Polled often: a small build's shards take tens of milliseconds, and the kill tests want it part-way.
    wait_until(lambda: done_shards(out) >= at_least, f"{at_least} done shards in {out}", exited(proc), step_s=0.005)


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


def outlived(processes: list[psutil.Process]) -> list[psutil.Process]:
    """Those of `processes` still running after a wait that only a hang outlasts (waits.HANG_S). A
    zombie has ended and is not counted: it waits only for its reaper, and an orphan's (the
    system's init) reaps when it will."""

    def running(p: psutil.Process) -> bool:
        try:
            return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return False

    with contextlib.suppress(AssertionError):  # the wait's failure is the answer: who is left
        wait_until(lambda: not any(running(p) for p in processes), "the processes to end")
    return [p for p in processes if running(p)]


def frozen_stage_processes(build_pid: int):
    """The stage processes of the build in process `build_pid` frozen: on a fast machine an
    unfrozen build of 15 shards can finish between "a shard is done" and the kill."""
    children = [p for p in psutil.Process(build_pid).children(recursive=True) if p.name().startswith("g3vla-")]
    assert children, "no stage process to act on"
    return frozen(children)

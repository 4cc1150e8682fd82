"""Build benchmarks, each a ratio measured side by side in one run (these machines are noisy):

- throughput: the rate of a simulator-depth build of the dataset aggregated 4 times (lerobot's own
  aggregate_datasets), from its first shard read to its last shard written, against decoding the
  same video files with plain PyAV (threads on, every frame converted to an array), the floor;
- teacher: the build with a fixed-rate teacher stand-in (benchmarks/standin_teacher.py, RGB only as
  pi3X) at R view-frames/s: the fraction of time it waits for input, and the rate the CPU workers
  feed it when it never waits; 1 against 2 CPU workers;
- size: bytes per view-frame of the cache against float32 raw targets, in total and per channel;
- memory: peak memory (the sum of PSS over the build's processes) of a build of the dataset
  against one of the dataset aggregated 4 times, each a fresh `g3vla-cache build`.

    python -m benchmarks.bench_build --dataset libero [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.report import write_json
from benchmarks.standin_teacher import standin_spec, wait_fraction
from cache_schemas.format import CHANNELS, FLOAT_CODEC, open_cache
from cache_schemas.profiles import DatasetProfile
from pipeline.build import BuildConfig
from pipeline.datasets import resolve_dataset
from pipeline.executors.base import BuildReport
from pipeline.executors.local import LocalExecutor
from teacher.registry import TeacherSpec

RATES = (100, 250, 500, 1000)


def _build(
    root: Path,
    profile: DatasetProfile,
    out: Path,
    workers: int = 2,
    teacher: TeacherSpec = TeacherSpec("sim_depth"),
    batch_size: int | None = None,
) -> BuildReport:
    return LocalExecutor(
        BuildConfig(dataset_root=root, profile=profile, out=out, teacher=teacher), workers=workers, batch_size=batch_size, progress=False
    ).build()


def _aggregate(root: Path, big: Path, copies: int) -> Path:
    from lerobot.datasets.aggregate import aggregate_datasets

    aggregate_datasets(
        repo_ids=[f"local/copy{k}" for k in range(copies)], aggr_repo_id="local/aggregated", roots=[root] * copies, aggr_root=big
    )
    return big


def decode_only(root: Path, profile: DatasetProfile, with_depth: bool = True) -> float:
    """Rows per second of plain PyAV over every video file the build reads, threads on, each frame
    converted to an array (RGB, and 12-bit depth codes)."""
    import av

    keys = [(c.rgb_key, "rgb24") for c in profile.cameras] + ([(c.depth_key, "gray12le") for c in profile.cameras] if with_depth else [])
    t0 = time.perf_counter()
    frames = 0
    for key, fmt in keys:
        for path in sorted((root / "videos" / key).rglob("*.mp4")):
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                for frame in container.decode(stream):
                    frame.to_ndarray(format=fmt)
                    frames += 1
    return frames / len(keys) / (time.perf_counter() - t0)


def throughput(big: Path, root: Path, profile: DatasetProfile, repeats: int = 1) -> dict:
    builds, decodes = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeats):
            large = _build(big, profile, Path(tmp) / f"l{k}")
            # From the first shard written to the last: the stage processes' start-up (and the
            # forkserver's, which only a process's first build pays) and the first shard left out.
            builds.append((large.frames - large.first_shard_frames) / (large.elapsed_s - large.first_shard_s))
            decodes.append(decode_only(root, profile))
    build_fps, decode_fps = float(np.mean(builds)), float(np.mean(decodes))
    return {
        "build_rows_per_s": build_fps,
        "decode_only_rows_per_s": decode_fps,
        "ratio": build_fps / decode_fps,
        "repeats": repeats,
        "workers": 2,
    }


def teacher_feed(big: Path, profile: DatasetProfile, batch_size: int = 32) -> dict:
    """The stand-in's waiting fraction at each rate, and the feed rate of 1 and 2 CPU workers."""
    result: dict = {"batch_size": batch_size, "waiting_fraction": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for rate in RATES:
            stats = Path(tmp) / f"r{rate}.json"
            _build(big, profile, Path(tmp) / f"r{rate}", teacher=standin_spec(rate, stats_file=stats), batch_size=batch_size)
            result["waiting_fraction"][str(rate)] = wait_fraction(stats)
        for workers in (1, 2):
            report = _build(big, profile, Path(tmp) / f"w{workers}", workers=workers, teacher=standin_spec(1e9), batch_size=batch_size)
            frames = report.frames - report.first_shard_frames
            result[f"feed_view_frames_per_s_{workers}_workers"] = frames * len(profile.cameras) / (report.elapsed_s - report.first_shard_s)
    result["scaling_2_over_1"] = result["feed_view_frames_per_s_2_workers"] / result["feed_view_frames_per_s_1_workers"]
    under = [r for r in RATES if result["waiting_fraction"][str(r)] < 0.05]
    result["highest_listed_rate_under_5pct_waiting"] = max(under) if under else None
    # A teacher faster than the workers feed waits; 95% of the feed rate keeps it under 5%.
    result["sustained_rate_estimate"] = 0.95 * result["feed_view_frames_per_s_2_workers"]
    return result


def size(cache_path: Path, sample: int = 32) -> dict:
    """Stored bytes of `targets` per view-frame against float32 (4 bytes x 4 channels x 224 x 224);
    per channel, each channel of a sample of frames compressed alone with the cache's codec."""
    cache = open_cache(cache_path)
    n, v = cache.num_frames, len(cache.cameras)
    stored = sum(f.stat().st_size for f in (cache_path / "targets").rglob("*") if f.is_file())
    raw_per_view_frame = 4 * len(CHANNELS) * 224 * 224
    rows = np.linspace(0, n - 1, min(sample, n)).round().astype(int)
    per_channel = {}
    targets = cache.array("targets")
    for c, name in enumerate(CHANNELS):
        nbytes = 0
        for r in rows:
            chunk = np.ascontiguousarray(targets[int(r)][:, c])  # (V, H, W) float16
            nbytes += len(_encode(chunk))
        per_channel[name] = nbytes / (len(rows) * v) / (4 * 224 * 224)
    return {
        "bytes_per_view_frame": stored / (n * v),
        "float32_bytes_per_view_frame": raw_per_view_frame,
        "ratio": stored / (n * v) / raw_per_view_frame,
        "per_channel_ratio_vs_float32": per_channel,
        "frames": n,
        "views": v,
    }


def _encode(chunk: np.ndarray) -> bytes:
    import numcodecs

    cfg = FLOAT_CODEC.to_dict()["configuration"]
    return numcodecs.Blosc(cname=cfg["cname"], clevel=cfg["clevel"], shuffle=numcodecs.Blosc.SHUFFLE).encode(chunk)


def _peak_pss_mib(dataset: Path, out: Path) -> float:
    """Peak of the summed PSS (shared pages split between their processes) of a fresh build's
    process tree, sampled every 0.1 s."""
    import psutil

    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "build", "--dataset", str(dataset), "--out", str(out), "--quiet", "--workers", "2"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    root, peak = psutil.Process(proc.pid), 0
    while proc.poll() is None:
        total = 0
        for p in [root, *root.children(recursive=True)]:
            try:
                total += p.memory_full_info().pss
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                pass
        peak = max(peak, total)
        time.sleep(0.1)
    if proc.returncode != 0:
        raise RuntimeError(f"build of {dataset} failed ({proc.returncode})")
    return peak / 2**20


def memory(root: Path, big: Path, copies: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        one = _peak_pss_mib(root, Path(tmp) / "c1")
        many = _peak_pss_mib(big, Path(tmp) / "c4")
        frames = (open_cache(Path(tmp) / "c1").num_frames, open_cache(Path(tmp) / "c4").num_frames)
    return {"peak_pss_mib_1x": one, f"peak_pss_mib_{copies}x": many, "ratio": many / one, "frames": frames, "copies": copies}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="libero")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--copies", type=int, default=4)
    parser.add_argument("--only", default="throughput,teacher,size,memory")
    args = parser.parse_args()
    root, profile = resolve_dataset(args.dataset)
    only = args.only.split(",")
    result: dict = {"dataset": str(root)}
    with tempfile.TemporaryDirectory() as tmp:
        big = _aggregate(root, Path(tmp) / "aggregated", args.copies)
        if "throughput" in only:
            result["throughput"] = throughput(big, root, profile)
        if "teacher" in only:
            result["teacher"] = teacher_feed(big, profile)
        if "size" in only:
            _build(root, profile, Path(tmp) / "cache")
            result["size"] = size(Path(tmp) / "cache")
        if "memory" in only:
            result["memory"] = memory(root, big, args.copies)
    print(json.dumps(result, indent=2))
    write_json(args.json, result)


if __name__ == "__main__":
    main()

"""Build benchmarks, each a ratio measured side by side in one run (these machines are noisy):

- throughput: a full simulator-depth build (decode, convert, teacher, write) against decoding the
  same videos of the same shards alone, the floor of the work; runs alternate A B A B;
- size: bytes per view-frame of the cache against float32 raw targets, in total and per channel;
- memory: peak RSS of a build of the dataset against a build of the dataset aggregated 4 times
  (lerobot's own aggregate_datasets), each in a fresh process.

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
from cache_schemas.format import CHANNELS, FLOAT_CODEC, open_cache
from pipeline.build import BuildConfig, ShardWorker, StageTimes, prepare_cache
from pipeline.datasets import resolve_dataset
from pipeline.executors.local import run_local


def _fresh_build(root: Path, profile, out: Path) -> float:
    config = BuildConfig(dataset_root=root, profile=profile, out=out)
    source, teacher = config.make_source(), config.make_teacher()
    cache = prepare_cache(config, source, teacher.info)
    t0 = time.perf_counter()
    times = run_local(ShardWorker(config, cache, source=source, teacher=teacher), list(range(cache.num_shards)), progress=False)
    return times.frames / (time.perf_counter() - t0)


def _decode_only(root: Path, profile, cache_path: Path) -> float:
    """Decode every shard's frames (RGB and depth, as the build does) and nothing else."""
    worker = ShardWorker(BuildConfig(dataset_root=root, profile=profile, out=cache_path))
    frames = 0
    t0 = time.perf_counter()
    for shard in range(worker.cache.num_shards):
        frames += len(worker.read(shard, StageTimes()).index)
    return frames / (time.perf_counter() - t0)


def throughput(root: Path, profile, repeats: int = 2) -> dict:
    builds, decodes = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeats):
            out = Path(tmp) / f"cache{k}"
            builds.append(_fresh_build(root, profile, out))
            decodes.append(_decode_only(root, profile, out))
    build_fps, decode_fps = float(np.mean(builds)), float(np.mean(decodes))
    return {"build_frames_per_s": build_fps, "decode_only_frames_per_s": decode_fps, "ratio": build_fps / decode_fps, "repeats": repeats}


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


# Peak RSS before the build (imports: torch, lerobot) and at its end; ru_maxrss is KiB on Linux.
_RSS_CHILD = """
import resource, sys
from pathlib import Path
from benchmarks.bench_build import _fresh_build
from pipeline.datasets import resolve_dataset
root, profile = resolve_dataset(sys.argv[1])
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
_fresh_build(root, profile, Path(sys.argv[2]))
print(before, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def _peak_rss_mib(dataset: str, out: Path) -> tuple[float, float]:
    """(peak RSS after imports, peak RSS of the whole build) in MiB, in a fresh process."""
    proc = subprocess.run([sys.executable, "-c", _RSS_CHILD, dataset, str(out)], capture_output=True, text=True, check=True)
    before, peak = proc.stdout.strip().splitlines()[-1].split()
    return int(before) / 1024, int(peak) / 1024


def memory(root: Path, copies: int = 4) -> dict:
    from lerobot.datasets.aggregate import aggregate_datasets

    with tempfile.TemporaryDirectory() as tmp:
        big = Path(tmp) / "aggregated"
        aggregate_datasets(repo_ids=[f"local/copy{k}" for k in range(copies)], aggr_repo_id="local/aggregated", roots=[root] * copies, aggr_root=big)
        base_1, one = _peak_rss_mib(str(root), Path(tmp) / "c1")
        base_n, many = _peak_rss_mib(str(big), Path(tmp) / "c4")
        frames = (open_cache(Path(tmp) / "c1").num_frames, open_cache(Path(tmp) / "c4").num_frames)
    return {
        "peak_rss_mib_1x": one,
        f"peak_rss_mib_{copies}x": many,
        "ratio": many / one,
        "build_growth_mib_1x": one - base_1,
        f"build_growth_mib_{copies}x": many - base_n,
        "frames": frames,
        "copies": copies,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="libero")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--skip-memory", action="store_true")
    args = parser.parse_args()
    root, profile = resolve_dataset(args.dataset)
    result = {"dataset": str(root), "throughput": throughput(root, profile)}
    with tempfile.TemporaryDirectory() as tmp:
        _fresh_build(root, profile, Path(tmp) / "cache")
        result["size"] = size(Path(tmp) / "cache")
    if not args.skip_memory:
        result["memory"] = memory(root)
    print(json.dumps(result, indent=2))
    write_json(args.json, result)


if __name__ == "__main__":
    main()

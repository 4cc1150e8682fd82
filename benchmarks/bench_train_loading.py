"""Training-time loading: samples/s from the cache against LeRobot's own dataloader, same frames.

    python -m benchmarks.bench_train_loading --cache PATH [--batches 24] [--batch-size 8] [--workers 0,1] [--json PATH]
    python -m benchmarks.bench_train_loading --dataset libero        # builds a temporary sim_depth cache first

Both sides load the same random global indices in the same batches, for every camera of the cache:

- cache: `trainer.data.CacheTrainingDataset` through its DataLoader, i.e. what training reads: the
  stored frames (uint8, 224, all views), the targets (float16, all views), K, c2w, valid, and the
  LeRobot state, action chunk and task of the same index;
- LeRobot: `LeRobotDataset(download_videos=False, video_backend="pyav")` with the action chunk as
  `delta_timestamps`, through a torch DataLoader: state, action chunk, task and the same cameras'
  RGB frames decoded from the videos (its float [0, 1] default). A recorded dataset also holds
  depth videos; they are removed from LeRobot's feature list for the run so that it decodes exactly
  the RGB frames the cache holds.

"Per worker": with --workers 0 the loading runs in the measuring process (one worker's work, no
IPC); with N > 0 it runs in N DataLoader workers and the figure is samples/s divided by N. Beside
wall-clock rates it reports samples per CPU-second of the measuring process and its workers, the
figure that other load on a shared machine does not move (LeRobot decodes the cameras in threads,
so its CPU-seconds can exceed its wall seconds). The two
loaders alternate in rounds so that other load on the machine hits both alike; each round's first
batch is not timed (worker start-up); the figure is the timed samples over the timed seconds.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.report import int_list, write_json
from trainer.data import CacheTrainingDataset, batch_rows
from trainer.text import ByteTokenizer


def build_cache(dataset: str, out: Path) -> Path:
    cmd = [sys.executable, "-m", "pipeline.cli", "build", "--dataset", dataset, "--out", str(out), "--quiet"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return out


class _Batches(torch.utils.data.Sampler):
    def __init__(self, batches: list[list[int]]):
        self.batches = batches

    def __len__(self) -> int:
        return len(self.batches)

    def __iter__(self):
        return iter(self.batches)


def _identity(batch):
    return batch


def cache_loader(data: CacheTrainingDataset, batches: list[list[int]], workers: int):
    return torch.utils.data.DataLoader(
        data,
        batch_sampler=_Batches(batches),
        collate_fn=_identity,
        num_workers=workers,
        worker_init_fn=_blosc_single_thread if workers else None,
    )


def _blosc_single_thread(_):
    import numcodecs.blosc

    numcodecs.blosc.use_threads = False
    torch.set_num_threads(1)


def lerobot_dataset(data: CacheTrainingDataset, chunk_size: int):
    from lerobot.datasets import LeRobotDataset

    fps = data.spec.fps
    ds = LeRobotDataset(
        data.attrs["dataset"].get("repo_id") or "local/dataset",
        root=data.dataset_root,
        download_videos=False,
        video_backend="pyav",
        delta_timestamps={"action": [k / fps for k in range(chunk_size)]},
    )
    keep = {c["rgb_key"] for c in data.attrs["dataset"]["profile"]["cameras"]}
    for key in [k for k, ft in ds.meta.info.features.items() if ft["dtype"] in ("video", "image") and k not in keep]:
        del ds.meta.info.features[key]  # decode the cache's RGB cameras only
    return ds, sorted(keep)


def lerobot_loader(ds, batches: list[list[int]], workers: int):
    return torch.utils.data.DataLoader(ds, batch_sampler=_Batches(batches), num_workers=workers)


def _cpu_seconds(procs: list) -> float:
    """CPU seconds of this process plus the loader's worker processes."""
    total = time.process_time()
    for p in procs:
        t = p.cpu_times()
        total += t.user + t.system
    return total


def timed(loader, batches: int) -> tuple[int, float, float]:
    """Samples, wall seconds and CPU seconds after the first batch (worker start-up and first reads
    excluded), measured before the workers are shut down."""
    import psutil

    it = iter(loader)
    next(it)
    procs = [psutil.Process(w.pid) for w in getattr(it, "_workers", [])]
    t0, c0 = time.perf_counter(), _cpu_seconds(procs)
    n = 0
    for _ in range(batches - 1):
        n += len(next(it)["index"])
    wall, cpu = time.perf_counter() - t0, _cpu_seconds(procs) - c0
    del it
    return n, wall, cpu


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--cache", type=Path, help="a built cache (its dataset must be where the cache says)")
    src.add_argument("--dataset", help="build a temporary sim_depth cache of this dataset ('libero' or a folder) first")
    parser.add_argument("--batches", type=int, default=24, help="batches per side and worker setting, in rounds")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--chunk-size", type=int, default=10)
    parser.add_argument("--workers", type=int_list(0), default="0,1", help="comma-separated DataLoader worker counts")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    import numcodecs.blosc

    numcodecs.blosc.use_threads = False
    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache or build_cache(args.dataset, Path(tmp) / "cache")
        data = CacheTrainingDataset(cache, chunk_size=args.chunk_size)
        data.tokenizer = ByteTokenizer()
        ds, rgb_keys = lerobot_dataset(data, args.chunk_size)
        per_round = max(1, args.batches // args.rounds)
        rows = []
        for workers in args.workers:
            totals = {"cache": [0, 0.0, 0.0], "lerobot": [0, 0.0, 0.0]}
            for r in range(args.rounds):
                batches = [
                    batch_rows(data.rows, args.batch_size, args.seed, r * (per_round + 1) + k).tolist() for k in range(per_round + 1)
                ]
                for name, loader in (("cache", cache_loader(data, batches, workers)), ("lerobot", lerobot_loader(ds, batches, workers))):
                    n, wall, cpu = timed(loader, len(batches))
                    for i, x in enumerate((n, wall, cpu)):
                        totals[name][i] += x
            per_worker = max(1, workers)
            rate = {k: n / s / per_worker for k, (n, s, _) in totals.items()}
            per_cpu = {k: n / c for k, (n, _, c) in totals.items()}
            rows.append(
                {
                    "workers": workers,
                    "cache_samples_per_s": rate["cache"],
                    "lerobot_samples_per_s": rate["lerobot"],
                    "ratio": rate["cache"] / rate["lerobot"],
                    "cache_samples_per_cpu_s": per_cpu["cache"],
                    "lerobot_samples_per_cpu_s": per_cpu["lerobot"],
                    "ratio_cpu": per_cpu["cache"] / per_cpu["lerobot"],
                    "samples": totals["cache"][0],
                }
            )

    result = {
        "cache": str(args.cache or f"temporary cache of {args.dataset}"),
        "frames": data.spec.num_views,
        "cameras": list(data.spec.cameras),
        "rgb_keys": rgb_keys,
        "cache_has_rgb": data.has_rgb,
        "batch_size": args.batch_size,
        "chunk_size": args.chunk_size,
        "rows": rows,
        "ratio": min(r["ratio"] for r in rows),
        "torch": torch.__version__,
    }
    print(
        f"training-time loading, {len(data.rows)} frames x {data.spec.num_views} views, batch {args.batch_size}, "
        f"{'cache rgb' if data.has_rgb else 'cache without rgb (frames decoded)'}; samples/s per worker\n"
    )
    print(
        "| workers | cache (frames + targets, all views) | LeRobot loader (same frames) | ratio | per CPU-second: cache / LeRobot | ratio |"
    )
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['workers']} | {r['cache_samples_per_s']:.0f} | {r['lerobot_samples_per_s']:.0f} | {r['ratio']:.1f}x "
            f"| {r['cache_samples_per_cpu_s']:.0f} / {r['lerobot_samples_per_cpu_s']:.0f} | {r['ratio_cpu']:.1f}x |"
        )
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()

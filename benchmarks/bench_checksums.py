"""What the cache's checksums cost (cache format 2), side by side in one run:

- build: frames/s of a full sim_depth build with checksums (crc32c on every chunk, the checksum
  table read back and written, cache_schemas/checksums.py) against the same build without them
  (the format 1 layout: chunk codecs without crc32c, no table; the shard index keeps zarr's default
  crc32c in both), alternating A B A B;
- training read: rows/s of `trainer.data.CacheTrainingDataset.__getitems__` (what a DataLoader
  worker runs: rgb, targets and the small arrays of a batch), on the same cache, with every chunk's
  crc32c checked against itself and the table, against the same reads with the check skipped;
- open: seconds to open the cache for reading with the check of the one-chunk-per-shard arrays
  (K, c2w, valid, indices, the table) against opening without it;
- verify: frames/s of `g3vla-cache verify` (every chunk of every shard read, checked and decoded),
  with 1 and with all CPUs.

The "without" sides exist only here: the benchmark switches the checks off by replacing the
functions that do them, for the length of one measurement.

    python -m benchmarks.bench_checksums --dataset libero [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from unittest import mock

import numpy as np

import cache_schemas.format as cache_format
import cache_schemas.rows as cache_rows
import cache_schemas.shard_writes as shard_writes
from benchmarks.report import write_json
from cache_schemas.shard_file import CRC_BYTES
from diagnostics.verify import is_sound, verify_cache
from pipeline.build import BuildConfig
from pipeline.datasets import resolve_dataset
from pipeline.executors.serial import SerialExecutor
from trainer.data import CacheTrainingDataset, batch_rows


@contextmanager
def without_build_checksums() -> Iterator[None]:
    """Caches written as format 1 wrote them: no crc32c after blosc, no checksum table."""
    with (
        mock.patch.object(cache_format, "chunk_codecs", lambda compressor: [compressor]),
        mock.patch.object(cache_format, "layout_of", lambda *_: None),
        mock.patch.object(shard_writes, "_record_checksums", lambda *_: None),
    ):
        yield


@contextmanager
def without_read_checks() -> Iterator[None]:
    with mock.patch.object(cache_rows, "verified_payload", lambda stored, _crc: memoryview(stored)[:-CRC_BYTES]):
        yield


def build_fps(root: Path, profile, out: Path) -> tuple[float, float]:
    """(frames/s of the whole build, milliseconds per frame of its write stage). The serial executor
    runs the steps in this process, so the patches above apply to them (the local executor's stage
    processes would import the modules afresh)."""
    report = SerialExecutor(BuildConfig(dataset_root=root, profile=profile, out=out), progress=False).build()
    return report.frames / report.elapsed_s, 1e3 * report.times.write / report.frames


def cache_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def read_rows_per_s(data: CacheTrainingDataset, batches: list[list[int]]) -> float:
    t0 = time.perf_counter()
    for batch in batches:
        data.__getitems__(batch)
    return sum(map(len, batches)) / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="libero")
    parser.add_argument("--repeats", type=int, default=2, help="builds per side, alternating")
    parser.add_argument("--batches", type=int, default=40, help="training batches per side and round")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    root, profile = resolve_dataset(args.dataset, None, None)
    result: dict = {"dataset": str(root)}
    with tempfile.TemporaryDirectory() as tmp:
        with_runs, without_runs = [], []
        for k in range(args.repeats):
            with_runs.append(build_fps(root, profile, Path(tmp) / f"with{k}"))
            with without_build_checksums():
                without_runs.append(build_fps(root, profile, Path(tmp) / f"without{k}"))
        (with_fps, with_write), (without_fps, without_write) = np.mean(with_runs, axis=0), np.mean(without_runs, axis=0)
        checked = Path(tmp) / "with0"
        result["build"] = {
            "with_checksums_frames_per_s": float(with_fps),
            "without_checksums_frames_per_s": float(without_fps),
            "ratio": float(with_fps / without_fps),
            "write_stage_ms_per_frame_with": float(with_write),
            "write_stage_ms_per_frame_without": float(without_write),
            "bytes_with": cache_bytes(checked),
            "bytes_without": cache_bytes(Path(tmp) / "without0"),
            "repeats": args.repeats,
        }

        data = CacheTrainingDataset(checked, chunk_size=10)
        totals = {"with": [], "without": []}
        for r in range(args.rounds):
            batches = [batch_rows(data.rows, args.batch_size, seed=0, step=r * args.batches + k).tolist() for k in range(args.batches)]
            totals["with"].append(read_rows_per_s(data, batches))
            with without_read_checks():
                totals["without"].append(read_rows_per_s(data, batches))
        result["training_read"] = {
            "with_checks_rows_per_s": float(np.mean(totals["with"])),
            "without_checks_rows_per_s": float(np.mean(totals["without"])),
            "ratio": float(np.mean(totals["with"]) / np.mean(totals["without"])),
            "batch_size": args.batch_size,
            "rows": args.rounds * args.batches * args.batch_size,
        }

        opens = {}
        for check in (True, False) * 3:
            t0 = time.perf_counter()
            cache = cache_format.open_cache(checked, check_checksums=check)
            opens.setdefault(check, []).append(time.perf_counter() - t0)
        result["open"] = {
            "checked_s": float(np.median(opens[True])),
            "unchecked_s": float(np.median(opens[False])),
            "check_ms_per_shard": float((np.median(opens[True]) - np.median(opens[False])) / cache.num_shards * 1e3),
            "shards": cache.num_shards,
        }

        result["verify"] = {}
        for workers in sorted({1, len(os.sched_getaffinity(0))}):
            report = verify_cache(checked, workers=workers, progress=False)
            assert is_sound(report), report
            result["verify"][f"workers_{workers}_frames_per_s"] = report["frames_per_s"]
        result["verify"]["frames"] = report["frames_checked"]

    b, t, v = result["build"], result["training_read"], result["verify"]
    print(
        f"checksums on {root}: build {b['with_checksums_frames_per_s']:.1f} vs {b['without_checksums_frames_per_s']:.1f} frames/s "
        f"(ratio {b['ratio']:.3f}; write stage {b['write_stage_ms_per_frame_with']:.2f} "
        f"vs {b['write_stage_ms_per_frame_without']:.2f} ms a frame; "
        f"bytes {b['bytes_with']} vs {b['bytes_without']}); training read {t['with_checks_rows_per_s']:.0f} vs "
        f"{t['without_checks_rows_per_s']:.0f} rows/s (ratio {t['ratio']:.3f}); "
        f"open check {result['open']['check_ms_per_shard']:.2f} ms per shard; verify {v}"
    )
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()

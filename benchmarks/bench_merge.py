"""What the recorder's merge costs (libero_sim/recording_parts.py), side by side in one run: seconds
of LeRobot's `aggregate_datasets` over N copies of the dataset (each copy standing for one recorded
part, as the recorder merges them), with the episodes' videos packed into shared mp4s (LeRobot's
default: every part remuxed into the growing file, up to 200 MB a file) against each part keeping
its own files (what the recorder does), one after the other, at two N so that the growth shows.

    python -m benchmarks.bench_merge --dataset libero [--copies 25,100] [--json out.json]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from benchmarks.report import int_list, write_json
from libero_sim.recording_parts import quiet_lerobot
from pipeline.datasets import resolve_dataset


def merge_s(root: Path, copies: int, out: Path, packed: bool) -> float:
    from lerobot.datasets.aggregate import aggregate_datasets

    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    with quiet_lerobot():
        aggregate_datasets(["local/part"] * copies, "local/merged", roots=[root] * copies, aggr_root=out, concatenate_videos=packed)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="libero")
    parser.add_argument("--copies", type=int_list(1), default="25,100", help="comma-separated numbers of parts merged")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    root, _ = resolve_dataset(args.dataset, None, None)
    meta = LeRobotDatasetMetadata("local/part", root=root)
    result: dict = {"dataset": str(root), "episodes_per_copy": meta.total_episodes, "video_keys": len(meta.video_keys), "rows": []}
    with tempfile.TemporaryDirectory() as tmp:
        for copies in args.copies:
            packed = merge_s(root, copies, Path(tmp) / "packed", packed=True)
            own = merge_s(root, copies, Path(tmp) / "own", packed=False)
            result["rows"].append({"copies": copies, "packed_s": packed, "own_files_s": own, "ratio_packed_over_own": packed / own})
            print(f"{copies} copies: packed {packed:.1f} s, own files {own:.1f} s", flush=True)
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()

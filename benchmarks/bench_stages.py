"""CPU milliseconds per row (one row = every camera view of a frame) of each build stage, for two ways
of running the stages, measured side by side in one process over the same shards.

CPU time (process_time: every thread of this process, the decoder's included) rather than wall time,
so other work on a shared machine changes the figures less. "before" is the plain way: lerobot's
decode path, and hand-offs pickled through a pipe; "after" is the build's: PyAV decoding straight
into arrays, and hand-offs through shared-memory slots (the difference is why the build uses them).

    python -m benchmarks.bench_stages --dataset libero [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import pickle
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from benchmarks.report import write_json
from cache_schemas.camera import resize_nearest, resize_rgb
from cache_schemas.format import RESOLUTION
from pipeline.build import BuildConfig, create_skeleton, open_for_build
from pipeline.convert import convert_batch
from pipeline.datasets import resolve_dataset
from pipeline.executors.slots import SlotLayout, Slots
from pipeline.record import ShardRecord
from pipeline.sources.lerobot_source import LeRobotSource
from pipeline.steps import build_steps
from pipeline.writer import to_float16


def _cpu(fn: Callable[[], object]) -> tuple[object, float]:
    t0 = time.process_time()
    out = fn()
    return out, time.process_time() - t0


def stage_costs(root: Path, profile, shard_size: int = 64) -> dict:
    import torch

    torch.set_num_threads(1)  # as in the stage processes
    with tempfile.TemporaryDirectory() as tmp:
        config = BuildConfig(dataset_root=root, profile=profile, out=Path(tmp) / "cache", shard_size=shard_size)
        source, teacher_info = config.make_source(), config.describe_teacher()
        create_skeleton(config, source, teacher_info)
        cache = open_for_build(config, source, teacher_info)
        read, teacher, write = build_steps(config)
        read.open()
        teacher.open(cache)
        write.open(cache)
        lerobot_source = LeRobotSource(root, profile, video_backend="lerobot:pyav")
        layout = SlotLayout(shard_size, len(profile.cameras))
        slots = Slots.create(layout, 1)
        acc: dict[str, float] = {}
        rows = 0

        def add(name: str, fn: Callable[[], object]) -> object:
            out, seconds = _cpu(fn)
            acc[name] = acc.get(name, 0.0) + seconds
            return out

        try:
            for shard in range(cache.num_shards):
                start, stop = cache.shard_bounds(shard)
                rows += stop - start
                add("decode rgb, lerobot", lambda: lerobot_source.read(start, stop, with_depth=False))
                add("decode rgb + depth, lerobot", lambda: lerobot_source.read(start, stop, with_depth=True))
                add("decode rgb, pyav", lambda: read.source.read(start, stop, with_depth=False))
                batch = add("decode rgb + depth, pyav", lambda: read.source.read(start, stop, with_depth=True))
                cams = list(batch.cameras.values())
                add("convert: rgb resize", lambda: [resize_rgb(x, RESOLUTION) for c in cams for x in c.rgb])
                add(
                    "convert: depth resize + float32",
                    lambda: [resize_nearest(x, RESOLUTION).astype(np.float32) for c in cams for x in c.depth],
                )
                add("convert (all)", lambda: convert_batch(batch, profile, read.output_transform, RESOLUTION))
                [item] = read([ShardRecord.todo(shard, start, stop)])
                targets = add("teacher sim_depth", lambda: teacher.batching.teacher.predict(item.teacher_batch()))
                add("hand-off, pickled through a pipe (frames + targets)", lambda: _pickle_round_trip(item.teacher_batch(), targets))
                add("hand-off, shared-memory slot (frames + targets)", lambda: _slot_round_trip(slots, item, targets))
                add("write: float16 cast", lambda: to_float16(targets))
                add("write: rgb to channels-first", lambda: np.ascontiguousarray(item.rgb.transpose(0, 1, 4, 2, 3)))
                add("write: targets compress + store", lambda: cache.array("targets").__setitem__(slice(start, stop), to_float16(targets)))
                add(
                    "write: rgb compress + store",
                    lambda: cache.array("rgb").__setitem__(slice(start, stop), np.ascontiguousarray(item.rgb.transpose(0, 1, 4, 2, 3))),
                )
                item.targets = targets
                add("write (all, with fsync and the done mark)", lambda: write([item]))
        finally:
            slots.close()
    per_row = {name: 1000 * seconds / rows for name, seconds in acc.items()}
    before = (
        per_row["decode rgb + depth, lerobot"]
        + per_row["convert (all)"]
        + per_row["teacher sim_depth"]
        + per_row["write (all, with fsync and the done mark)"]
        + per_row["hand-off, pickled through a pipe (frames + targets)"]
    )
    after = (
        per_row["decode rgb + depth, pyav"]
        + per_row["convert (all)"]
        + per_row["teacher sim_depth"]
        + per_row["write (all, with fsync and the done mark)"]
        + per_row["hand-off, shared-memory slot (frames + targets)"]
    )
    # A GPU teacher (pi3X) takes RGB only: the host's work per row is decode rgb, convert, write, hand-off.
    host_gpu_build = (
        per_row["decode rgb, pyav"]
        + per_row["convert: rgb resize"]
        + per_row["write (all, with fsync and the done mark)"]
        + per_row["hand-off, shared-memory slot (frames + targets)"]
    )
    return {
        "cpu_ms_per_row": per_row,
        "sim_depth_total_before": before,
        "sim_depth_total_after": after,
        "rgb_teacher_host_ms_per_row": host_gpu_build,
        "rows": rows,
        "views": len(profile.cameras),
    }


def _pickle_round_trip(frames, targets: np.ndarray) -> None:
    pickle.loads(pickle.dumps((frames, targets), protocol=pickle.HIGHEST_PROTOCOL))


def _slot_round_trip(slots: Slots, item, targets: np.ndarray) -> None:
    n = item.num_rows
    slots.array(0, "rgb", n)[...] = item.rgb
    slots.array(0, "depth", n)[...] = item.depth
    slots.array(0, "targets", n)[...] = targets


def h100_cores(host_ms_per_row: float, views: int, view_frames_per_s: float = 900.0, max_wait: float = 0.05) -> float:
    """Cores whose CPU keeps a teacher at `view_frames_per_s` waiting under `max_wait` of the time."""
    rows_per_s = view_frames_per_s / views
    return host_ms_per_row / 1000 * rows_per_s / (1 - max_wait)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="libero")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    root, profile = resolve_dataset(args.dataset)
    result = {"dataset": str(root), "stages": stage_costs(root, profile)}
    result["stages"]["h100_cores"] = h100_cores(result["stages"]["rgb_teacher_host_ms_per_row"], result["stages"]["views"])
    print(json.dumps(result, indent=2))
    write_json(args.json, result)


if __name__ == "__main__":
    main()

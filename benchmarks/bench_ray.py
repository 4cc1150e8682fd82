"""Ray executor scaling: a CPU-bound simulator-depth build with 2 Ray workers against 1, each on a
fresh cache, in one Ray session started once. Frames/s count the shard phase only: Ray's and the
actors' start-up (each opens the dataset and builds its teacher) are reported apart.

    python -m benchmarks.bench_ray --dataset libero [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from benchmarks.report import write_json
from pipeline.build import BuildConfig, prepare_cache
from pipeline.datasets import resolve_dataset
from pipeline.executors import ray_executor


def timed_build(ray, root: Path, profile, out: Path, workers: int, shard_size: int) -> tuple[float, float]:
    """(frames/s of the shard phase, start-up seconds)."""
    config = BuildConfig(dataset_root=root, profile=profile, out=out, shard_size=shard_size)
    cache = prepare_cache(config, config.make_source(), config.describe_teacher())
    times = ray_executor.run_with_actors(ray, config, list(range(cache.num_shards)), workers, 0.0, progress=False)
    return times.frames / times.extra["shards_s"], times.extra["startup_s"]


def scaling(root: Path, profile, shard_size: int = 16) -> dict:
    import ray

    ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            one, start_one = timed_build(ray, root, profile, Path(tmp) / "w1", 1, shard_size)
            two, start_two = timed_build(ray, root, profile, Path(tmp) / "w2", 2, shard_size)
    finally:
        ray.shutdown()
    return {
        "frames_per_s_1_worker": one,
        "frames_per_s_2_workers": two,
        "ratio": two / one,
        "startup_s_1_worker": start_one,
        "startup_s_2_workers": start_two,
        "shard_size": shard_size,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="libero")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    root, profile = resolve_dataset(args.dataset)
    result = {"dataset": str(root), "ray": scaling(root, profile)}
    print(json.dumps(result, indent=2))
    write_json(args.json, result)


if __name__ == "__main__":
    main()

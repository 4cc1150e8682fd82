"""The Ray executor (Ray Data's streaming execution, `--executor ray`) against the local one
(`--executor local`, stage processes) on one machine: same data, same worker count, one Ray
session started once; alternating A B A B. The rate is frames over the whole `run` (actor and
stage-process start-up included, for both alike).

    python -m benchmarks.bench_ray --dataset libero [--json out.json] [--repeats 1]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.report import write_json
from pipeline.build import BuildConfig
from pipeline.datasets import resolve_dataset
from pipeline.executors import make_executor

EXECUTORS = {"ray": "ray", "local": "local"}


def compare(root: Path, profile, workers: int = 2, shard_size: int = 16, repeats: int = 1) -> dict:
    import ray

    ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
    rates: dict[str, list[float]] = {name: [] for name in EXECUTORS}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for k in range(repeats):
                for name, kind in EXECUTORS.items():
                    config = BuildConfig(dataset_root=root, profile=profile, out=Path(tmp) / f"{name}{k}", shard_size=shard_size)
                    report = make_executor(kind, config, workers=workers, progress=False).build()
                    rates[name].append(report.frames / report.elapsed_s)
    finally:
        ray.shutdown()
    result = {f"frames_per_s_{name}": float(np.mean(r)) for name, r in rates.items()}
    result.update(
        {
            "ratio": result["frames_per_s_ray"] / result["frames_per_s_local"],
            "workers": workers,
            "shard_size": shard_size,
            "repeats": repeats,
        }
    )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="libero")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    root, profile = resolve_dataset(args.dataset)
    result = {"dataset": str(root), "ray": compare(root, profile, repeats=args.repeats)}
    print(json.dumps(result, indent=2))
    write_json(args.json, result)


if __name__ == "__main__":
    main()

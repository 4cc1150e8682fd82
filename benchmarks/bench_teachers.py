"""Throughput of each learned teacher, as the build runs it: `predict` on 224 x 224 uint8 frames of
one view (the cache's grid), so each teacher's own resizing to its native resolution is counted.

    python -m benchmarks.bench_teachers --teachers pi3x,da3:small,moge2:vits-normal --batch-sizes 1,4
    python -m benchmarks.bench_teachers --device cuda --teachers pi3x,da3:base,moge2:vitl-normal --batch-sizes probe

`--batch-sizes probe` runs each teacher at the batch the build would probe on the device (doubling
until it does not fit, pipeline/teacher_batch.py). Weights are random: throughput does not depend
on their values. On CUDA each teacher runs its default compute dtype (bf16); on the CPU, float32.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.report import int_list, write_json
from pipeline.teacher_batch import probe_batch_size
from teacher.base import BuildTarget, Teacher, TeacherBatch
from teacher.registry import TeacherSpec, build_teacher

SIZE = 224
# name:size -> the options that build it with random weights at that size
SIZE_OPTION = {"pi3x": None, "da3": "da3_preset", "moge2": "moge2_preset"}


def teacher_options(name: str, size: str | None) -> dict[str, Any]:
    if name not in SIZE_OPTION:
        raise SystemExit(f"error: unknown teacher {name!r}; expected one of {', '.join(SIZE_OPTION)}")
    option = SIZE_OPTION[name]
    if size and option is None:
        raise SystemExit(f"error: {name} has one size")
    return {"random_init": True, **({option: size} if size else {})}


def frames(count: int) -> TeacherBatch:
    rng = np.random.default_rng(0)
    K = np.array([[SIZE, 0.0, SIZE / 2], [0.0, SIZE, SIZE / 2], [0.0, 0.0, 1.0]])
    return TeacherBatch(
        rgb=rng.integers(0, 256, (count, 1, SIZE, SIZE, 3), dtype=np.uint8),
        K=np.broadcast_to(K, (count, 1, 3, 3)).copy(),
        depth=None,
        valid=np.ones((count, 1), bool),
        c2w=np.broadcast_to(np.eye(4), (count, 1, 4, 4)).copy(),
    )


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def measure(teacher: Teacher, batch_size: int, iters: int, warmup: int, device: str) -> float:
    """Seconds per `predict` call of `batch_size` frames."""
    batch = frames(batch_size)
    for _ in range(warmup):
        teacher.predict(batch)
    _sync(device)
    start = time.perf_counter()
    for _ in range(iters):
        teacher.predict(batch)
    _sync(device)
    return (time.perf_counter() - start) / iters


def bench_one(spec: str, device: str, batch_sizes: list[int] | None, iters: int, warmup: int) -> dict[str, Any]:
    name, _, size = spec.partition(":")
    teacher = build_teacher(TeacherSpec(name, teacher_options(name, size or None), BuildTarget(device=device, batch_size=64)))
    sizes = batch_sizes or [probe_batch_size(teacher, views=1, needs_depth=False)]
    params = sum(p.numel() for p in teacher.net.parameters()) if hasattr(teacher, "net") else None
    rows = []
    for b in sizes:
        teacher.batch_size = b
        seconds = measure(teacher, b, iters, warmup, device)
        rows.append({"batch_size": b, "seconds_per_batch": seconds, "frames_per_s": b / seconds})
        print(f"{spec:>18}  batch {b:>3}: {b / seconds:8.3f} frames/s", flush=True)
    config = teacher.info.config
    return {
        "teacher": spec,
        "parameters": params,
        "compute_dtype": config.get("compute_dtype"),
        "rows": rows,
        "config": {k: config[k] for k in ("preset", "resolution", "num_tokens") if k in config},
    }


def _batch_sizes(text: str) -> list[int] | None:
    """`--batch-sizes`: 'probe' (None: the batch the build would probe on the device) or a list."""
    return None if text == "probe" else int_list(1)(text)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--teachers", default="pi3x,da3:small,da3:base,da3:large,da3:giant,moge2:vits-normal,moge2:vitb-normal,moge2:vitl-normal"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch-sizes", type=_batch_sizes, default="1,4", help="comma-separated, or 'probe'")
    parser.add_argument("--iters", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument(
        "--threads", type=int, default=None, help="torch.set_num_threads for CPU runs (1 on a machine that is busy otherwise)"
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else f"cpu ({torch.get_num_threads()} threads)"
    results = {
        "device": device_name,
        "image_size": SIZE,
        "iters": args.iters,
        "warmup": args.warmup,
        "torch": torch.__version__,
        "teachers": [bench_one(spec, args.device, args.batch_sizes, args.iters, args.warmup) for spec in args.teachers.split(",")],
    }
    if args.json:
        write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()

"""Throughput of Pi3XTeacher.predict_raw at 224 x 224, one frame per sequence.

    python -m benchmarks.bench_pi3x --config full --device cuda --batch-sizes 1,4,16 --iters 10 \
        --peak-tflops 989 --json runs/bench_pi3x.json

Weights are random (throughput does not depend on their values). FLOPs per frame are counted once
with torch.utils.flop_counter.FlopCounterMode on a fake-tensor copy of the network (matmuls,
convolutions and attention; norms, activations and resizes are not counted), so achieved TFLOP/s is
a lower bound on the work done.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import torch
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.report import int_list, write_json
from teacher.pi3x import Pi3XConfig, Pi3XNet, Pi3XTeacher

SIZE = 224
DTYPES = {"auto": None, "float32": torch.float32, "bfloat16": torch.bfloat16}


def flops_per_frame(config: Pi3XConfig) -> int:
    # Fake CPU tensors: shapes propagate and FLOPs are counted, nothing is allocated or computed.
    with FakeTensorMode():
        net = Pi3XNet(config)
        images = torch.zeros(1, 3, SIZE, SIZE)
        counter = FlopCounterMode(display=False)
        with counter, torch.no_grad():
            net(images)
    return counter.get_total_flops()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(teacher: Pi3XTeacher, batch_size: int, iters: int, warmup: int) -> float:
    """Seconds per call of predict_raw on a batch already on the device."""
    images = torch.rand(batch_size, 3, SIZE, SIZE, device=teacher.device)
    for _ in range(warmup):
        teacher.predict_raw(images)
    _sync(teacher.device)
    start = time.perf_counter()
    for _ in range(iters):
        teacher.predict_raw(images)
    _sync(teacher.device)
    return (time.perf_counter() - start) / iters


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=("full", "tiny"), default="full")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtype", choices=tuple(DTYPES), default="auto", help="auto: bf16 on CUDA, fp32 on CPU")
    parser.add_argument("--batch-sizes", type=int_list(1), default="1,4,16")
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--peak-tflops", type=float, default=None, help="device peak for the chosen dtype")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads for CPU runs")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    if args.threads:
        torch.set_num_threads(args.threads)
    config = Pi3XConfig.full() if args.config == "full" else Pi3XConfig.tiny()
    flops = flops_per_frame(config)
    teacher = Pi3XTeacher.random_init(config, device=args.device, seed=0, dtype=DTYPES[args.dtype])
    device = teacher.device
    device_name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({torch.get_num_threads()} threads)"

    rows = []
    for batch_size in args.batch_sizes:
        seconds = measure(teacher, batch_size, args.iters, args.warmup)
        fps = batch_size / seconds
        tflops = flops * fps / 1e12
        row = {"batch_size": batch_size, "seconds_per_batch": seconds, "frames_per_s": fps, "tflops": tflops}
        if args.peak_tflops:
            row["fraction_of_peak"] = tflops / args.peak_tflops
        if device.type == "cuda":
            row["max_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
        rows.append(row)

    result = {
        "config": args.config,
        "device": device_name,
        "dtype": teacher.info.config["compute_dtype"],
        "image_size": SIZE,
        "gflop_per_frame": flops / 1e9,
        "iters": args.iters,
        "warmup": args.warmup,
        "peak_tflops": args.peak_tflops,
        "torch": torch.__version__,
        "rows": rows,
    }
    print(
        f"pi3X predict_raw, {args.config} config, {device_name}, {result['dtype']}, "
        f"{SIZE}x{SIZE}, {flops / 1e9:.1f} GFLOP/frame (counted)\n"
    )
    print("| batch | s/batch | frames/s | TFLOP/s | of peak |")
    print("|---:|---:|---:|---:|---:|")
    for row in rows:
        peak = f"{row['fraction_of_peak']:.1%}" if "fraction_of_peak" in row else "n/a"
        print(f"| {row['batch_size']} | {row['seconds_per_batch']:.3f} | {row['frames_per_s']:.2f} | {row['tflops']:.3f} | {peak} |")
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()

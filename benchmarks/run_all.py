"""`make bench`: every benchmark, each in its own process, then one table as markdown and JSON.

Each figure is a ratio measured side by side in one run, so machine noise hits both sides alike.
The JSON lands in benchmarks/results.json (override with --json).

    python -m benchmarks.run_all [--dataset libero] [--json PATH] [--only build,ray,...]

With --only, the named benchmarks' results replace theirs in the JSON and the others' are kept, so
a change that touches one part of the code reruns that part's figures.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

# name -> (module, extra arguments); each module accepts --json PATH and --dataset where relevant.
BENCHMARKS: dict[str, tuple[str, list[str]]] = {
    "stages": ("benchmarks.bench_stages", ["--dataset", "{dataset}"]),
    "build": ("benchmarks.bench_build", ["--dataset", "{dataset}"]),
    "ray": ("benchmarks.bench_ray", ["--dataset", "{dataset}"]),
    "train_loading": ("benchmarks.bench_train_loading", ["--dataset", "{dataset}"]),
    "train_step": ("benchmarks.bench_train_step", []),
    "eval": ("benchmarks.bench_eval", ["--steps", "120", "--trials", "2"]),
    "serve": ("benchmarks.bench_serve", ["--dataset", "{dataset}"]),
    "checksums": ("benchmarks.bench_checksums", ["--dataset", "{dataset}"]),
    "merge": ("benchmarks.bench_merge", ["--dataset", "{dataset}"]),
    "pi3x": ("benchmarks.bench_pi3x", ["--config", "full", "--device", "cpu", "--batch-sizes", "1,2", "--iters", "2"]),
    "teachers": (
        "benchmarks.bench_teachers",
        ["--device", "cpu", "--batch-sizes", "1,4", "--iters", "1", "--warmup", "0", "--threads", "1"],
    ),
}


def run(name: str, dataset: str, tmp: Path) -> dict:
    module, extra = BENCHMARKS[name]
    out = tmp / f"{name}.json"
    args = [sys.executable, "-m", module, *[a.format(dataset=dataset) for a in extra], "--json", str(out)]
    print(f"== {name}: {' '.join(args[1:])}", file=sys.stderr, flush=True)
    proc = subprocess.run(args, stdout=subprocess.DEVNULL)
    if proc.returncode != 0:
        return {"error": f"exit status {proc.returncode}"}
    return json.loads(out.read_text())


def rows(results: dict) -> list[tuple[str, str, str]]:
    """(figure, measured, how) rows of the table."""
    out = []

    def get(*keys):
        node = results
        for k in keys:
            if not isinstance(node, dict) or k not in node:
                return None
            node = node[k]
        return node

    def add(figure, value, how, fmt="{:.2f}"):
        out.append((figure, "n/a" if value is None else fmt.format(value), how))

    stages = get("stages", "stages", "cpu_ms_per_row") or {}
    for name, ms in stages.items():
        add(f"CPU ms/row: {name}", ms, "one process, CPU time (decoder threads included), every shard of the dataset")
    add(
        "CPU ms/row sim_depth build, before -> after",
        get("stages", "stages", "sim_depth_total_before"),
        "lerobot decode + pickled hand-offs",
        "{:.1f}",
    )
    add("  after", get("stages", "stages", "sim_depth_total_after"), "PyAV decode + shared-memory hand-offs", "{:.1f}")
    add(
        "CPU ms/row with an RGB-only GPU teacher",
        get("stages", "stages", "rgb_teacher_host_ms_per_row"),
        "decode rgb + resize + write + hand-off",
        "{:.1f}",
    )
    add(
        "cores an H100 pi3X build needs",
        get("stages", "stages", "h100_cores"),
        "that CPU cost x 450 rows/s (900 view-frames/s, 2 views), under 5% teacher waiting",
        "{:.1f}",
    )
    add(
        "build / decode-only rows/s",
        get("build", "throughput", "ratio"),
        "sim_depth build (2 workers, dataset x4, first shard written to the last) vs plain PyAV over the same files, threads on",
    )
    add("build rows/s", get("build", "throughput", "build_rows_per_s"), "local executor, 2 workers, 2 cameras", "{:.1f}")
    for rate, frac in (get("build", "teacher", "waiting_fraction") or {}).items():
        add(f"stand-in teacher at {rate} view-frames/s: waiting", frac, "fraction of its time with no input (2 workers, RGB only)")
    add(
        "highest listed R with < 5% waiting",
        get("build", "teacher", "highest_listed_rate_under_5pct_waiting"),
        "of 100, 250, 500, 1000 view-frames/s",
        "{}",
    )
    add(
        "feed rate, 2 workers (view-frames/s)",
        get("build", "teacher", "feed_view_frames_per_s_2_workers"),
        "stand-in that never waits",
        "{:.0f}",
    )
    add("stage processes, 2 workers / 1 worker", get("build", "teacher", "scaling_2_over_1"), "same, 1 and 2 CPU workers")
    add(
        "cache bytes / float32 targets",
        get("build", "size", "ratio"),
        "stored `targets` bytes per view-frame vs 4 x 4 x 224 x 224",
        "{:.3f}",
    )
    for ch, v in (get("build", "size", "per_channel_ratio_vs_float32") or {}).items():
        add(f"  channel {ch} / float32", v, "that channel alone, cache codec, sampled frames", "{:.3f}")
    add(
        "peak memory 4x / 1x frames",
        get("build", "memory", "ratio"),
        "summed PSS of the build's processes; dataset aggregated 4x with lerobot",
    )
    add("Ray / local executor frames/s", get("ray", "ray", "ratio"), "same data, 2 workers, one Ray session, start-up included")
    add("cache loading / LeRobot loader", get("train_loading", "ratio"), "samples/s per worker, same frames")
    add("small policy step: with / without geometry", get("train_step", "ratio"), "same run, CPU")
    for clients in (1, 2):
        add(
            f"eval trials/min, {clients} client{'s' if clients > 1 else ''}: now / previous loop",
            get("eval", f"clients_{clients}", "trials_per_min_ratio_now_vs_previous"),
            "same LIBERO trials cut to 120 steps, chunks of 8 executing 5; previous: every step renders RGB + depth, hard resets",
        )
    add("eval trials/min: 2 clients / 1 client", get("eval", "trials_per_min_ratio_2_vs_1_clients"), "today's loop, same trials")
    add(
        "eval loop step / step rendering both cameras",
        get("eval", "loop_step_vs_rgb_step"),
        "env.step averaged over a trial (1 client) vs one rendering both cameras' RGB at 256",
    )
    add(
        "eval trial start s, soft / hard reset",
        get("eval", "trial_start", "soft_s"),
        "reset, init state, 10 wait steps; hard (previous) "
        + ("n/a" if get("eval", "trial_start", "hard_s") is None else f"{get('eval', 'trial_start', 'hard_s'):.2f} s"),
    )
    add(
        "eval full protocol hours on 8 cores",
        get("eval", "full_protocol", "hours_on_8_cores"),
        "4 suites x 10 tasks x 50 trials, every trial to its limit",
        "{:.1f}",
    )
    for row in get("serve", "rows") or []:
        add(
            f"policy server, {row['clients']} clients: batched / unbatched req/s",
            row["throughput_ratio"],
            f"small policy, CPU; batched {row['batched']['requests_per_s']:.2f} req/s "
            f"(mean batch {row['batched']['mean_batch_size']:.2f}), "
            f"p50/p99 {row['batched']['p50_ms']:.0f}/{row['batched']['p99_ms']:.0f} ms "
            f"vs {row['unbatched']['p50_ms']:.0f}/{row['unbatched']['p99_ms']:.0f} ms",
        )
    add(
        "wire format / forward pass",
        get("serve", "serialisation", "ratio"),
        "pack + unpack + decode a two-camera 256 px observation vs one small-policy forward",
        "{:.4f}",
    )
    add(
        "forward per observation, batch 8 / batch 1",
        get("serve", "serialisation", "batch8_over_batch1_per_observation"),
        "small policy, in process, CPU",
    )
    add(
        "build with / without checksums",
        get("checksums", "build", "ratio"),
        "sim_depth build, format 2 vs the format 1 layout, alternating",
        "{:.3f}",
    )
    add(
        "training read with / without checksum checks",
        get("checksums", "training_read", "ratio"),
        "CacheTrainingDataset batches, same cache, same rows",
        "{:.3f}",
    )
    add(
        "verify frames/s, 1 worker",
        get("checksums", "verify", "workers_1_frames_per_s"),
        "every chunk of every shard read, checked, decoded",
        "{:.0f}",
    )
    for row in get("merge", "rows") or []:
        add(
            f"recording merge of {row['copies']} parts, packed / own video files",
            row["ratio_packed_over_own"],
            f"lerobot aggregate_datasets, one after the other; packed {row['packed_s']:.1f} s, own files {row['own_files_s']:.1f} s "
            f"({get('merge', 'episodes_per_copy')} episodes a part)",
        )
    for row in get("pi3x", "rows") or []:
        add(
            f"pi3x full frames/s, batch {row['batch_size']}",
            row["frames_per_s"],
            f"random weights, 224 x 224, {get('pi3x', 'device')}, {get('pi3x', 'dtype')}",
            "{:.3f}",
        )
    for teacher in get("teachers", "teachers") or []:
        native = ", ".join(f"{k} {v}" for k, v in teacher["config"].items() if k != "preset")
        for row in teacher["rows"]:
            add(
                f"{teacher['teacher']} frames/s, batch {row['batch_size']}",
                row["frames_per_s"],
                f"predict on 224 x 224 frames{f' ({native})' if native else ''}, random weights, "
                f"{get('teachers', 'device')}, {teacher['compute_dtype']}",
                "{:.3f}",
            )
    return out


def markdown(table: list[tuple[str, str, str]]) -> str:
    lines = ["| figure | measured | how |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in table]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="libero")
    parser.add_argument("--json", type=Path, default=Path("benchmarks/results.json"))
    parser.add_argument("--only", default=",".join(BENCHMARKS))
    args = parser.parse_args()
    chosen = args.only.split(",")
    results = json.loads(args.json.read_text()) if set(chosen) != set(BENCHMARKS) and args.json.is_file() else {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in chosen:
            results[name] = run(name, args.dataset, Path(tmp))
    args.json.write_text(json.dumps(results, indent=2))
    print(markdown(rows(results)))
    print(f"\nJSON: {args.json}")


if __name__ == "__main__":
    main()

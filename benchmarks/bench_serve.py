"""The policy server under load: requests/s and latency for 1, 2, 4, 8 concurrent clients, with and
without dynamic batching, side by side in one run; and the cost of the wire format against the
forward pass.

    python -m benchmarks.bench_serve [--policy RUN_DIR | --cache PATH | --dataset libero] \
        [--clients 1,2,4,8] [--requests 16] [--window-ms 5] [--threads 1] [--json PATH]

Without --policy, a small policy (trainer/recipes/small_cpu.json, the real size; one training step:
the weights' values do not change the cost) is trained on a sim_depth cache of --dataset. Two
`g3vla-serve` processes run at once on 127.0.0.1: `unbatched` (--max-batch 1) and `batched`
(--batch-window-ms W --max-batch 16). For each client count the two are measured in turn (so
machine noise hits both alike): every client holds one connection and sends its requests one
after another, each request a distinct two-camera 256 px observation; latency is send to reply,
measured by the client. The mean batch size is the mean over replies of `server_timing.batch_size`.

Serialisation: a two-camera 256 px observation packed and unpacked (serving/codec.py) and decoded
(serving/protocol.py), against one forward pass of the same policy in this process (median times).
And the bound on what batching can gain: the forward time per observation at batch 8 against batch
1, in this process.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.report import int_list, write_json
from cache_schemas.observation import Observation
from serving import codec, protocol
from serving.client import PolicyClient

REPO = Path(__file__).resolve().parents[1]
SIZE = 256


def observation(cameras: list[str], state_dim: int, i: int) -> Observation:
    rng = np.random.default_rng(i)
    K = np.array([[309.0, 0.0, SIZE / 2], [0.0, 309.0, SIZE / 2], [0.0, 0.0, 1.0]], np.float32)
    pose = np.eye(4, dtype=np.float32)
    pose[:3, 3] = rng.normal(size=3)
    return Observation(
        images={c: rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8) for c in cameras},
        intrinsics={c: K for c in cameras},
        extrinsics={c: pose for c in cameras},
        state=rng.normal(size=state_dim).astype(np.float32),
        prompt=f"put the bowl on plate {i}",
    )


def train_small_policy(cache: Path, out: Path) -> Path:
    cmd = [
        sys.executable,
        "-m",
        "trainer.cli",
        "--cache",
        str(cache),
        "--out",
        str(out),
        "--stage1-steps",
        "1",
        "--stage2-steps",
        "0",
        "--batch-size",
        "2",
        "--workers",
        "0",
        "--quiet",
    ]
    subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
    return out


class Server:
    def __init__(self, policy: Path, threads: int, *extra: str):
        env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": str(threads)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "serving.cli", "--policy", str(policy), "--port", "0", *extra],
            cwd=REPO,
            stderr=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            text=True,
            env=env,
        )
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            line = self.proc.stderr.readline()
            if not line:
                break
            if line.startswith("serving "):
                self.url = "ws://" + line.split(" on ws://")[1].split()[0]
                return
        self.proc.kill()
        raise RuntimeError(f"server did not start: {line}")

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)


def load(url: str, clients: int, requests: int, observations: list[dict]) -> dict:
    latencies: list[float] = []
    batch_sizes: list[int] = []
    lock = threading.Lock()
    connections = [PolicyClient(url) for _ in range(clients)]  # connected before the clock starts

    def client_loop(c: int) -> None:
        for r in range(requests):
            msg = observations[(c * requests + r) % len(observations)]
            t0 = time.perf_counter()
            reply = connections[c].infer(msg)
            dt = time.perf_counter() - t0
            with lock:
                latencies.append(dt)
                batch_sizes.append(int(reply["server_timing"]["batch_size"]))

    threads = [threading.Thread(target=client_loop, args=(c,)) for c in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    for conn in connections:
        conn.close()
    ms = np.array(latencies) * 1000.0
    return {
        "requests_per_s": len(latencies) / wall,
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_batch_size": float(np.mean(batch_sizes)),
        "requests": len(latencies),
    }


def serialisation(policy_dir: Path, iters: int) -> dict:
    from trainer.inference import load_policy

    policy = load_policy(policy_dir, "cpu")
    meta = policy.metadata
    obs = observation(meta["cameras"][:2], meta["state_dim"], 0)
    msg = protocol.encode_observation(obs, noise_seed=1)
    codec_s, forward_s = [], []
    for _ in range(iters):
        t0 = time.perf_counter()
        data = codec.packb(msg)
        decoded, _ = protocol.decode_request(codec.unpackb(data), meta["cameras"], meta["state_dim"])
        t1 = time.perf_counter()
        policy.infer(decoded, noise_seed=1)
        t2 = time.perf_counter()
        codec_s.append(t1 - t0)
        forward_s.append(t2 - t1)
    codec_ms, forward_ms = 1000 * statistics.median(codec_s), 1000 * statistics.median(forward_s)
    # What batching can gain at most: the forward time per observation at batch 8 against batch 1,
    # alternated so both see the same machine.
    eight = [observation(meta["cameras"][:2], meta["state_dim"], i) for i in range(8)]
    per_obs = {1: [], 8: []}
    for _ in range(max(2, iters // 4)):
        for b in (1, 8):
            t0 = time.perf_counter()
            policy.infer_batch(eight[:b], [1] * b)
            per_obs[b].append((time.perf_counter() - t0) / b)
    batch1_ms, batch8_ms = 1000 * statistics.median(per_obs[1]), 1000 * statistics.median(per_obs[8])
    return {
        "message_bytes": len(data),
        "pack_unpack_decode_ms": codec_ms,
        "forward_ms": forward_ms,
        "ratio": codec_ms / forward_ms,
        "forward_ms_per_observation_batch1": batch1_ms,
        "forward_ms_per_observation_batch8": batch8_ms,
        "batch8_over_batch1_per_observation": batch8_ms / batch1_ms,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", type=Path, default=None)
    parser.add_argument("--cache", type=Path, default=None)
    parser.add_argument("--dataset", default="libero")
    parser.add_argument("--clients", type=int_list(1), default="1,2,4,8")
    parser.add_argument("--requests", type=int, default=16, help="per client")
    parser.add_argument("--window-ms", type=float, default=5.0)
    parser.add_argument("--serialisation-iters", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each server and of the in-process forward pass")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        policy = args.policy
        if policy is None:
            cache = args.cache
            if cache is None:
                from benchmarks.bench_train_loading import build_cache

                cache = build_cache(args.dataset, Path(tmp) / "cache")
            policy = train_small_policy(cache, Path(tmp) / "run")
        result: dict = {
            "machine": f"{os.cpu_count()} CPU cores",
            "load_average_at_start": os.getloadavg()[0],
            "torch_threads": args.threads,
            "image_px": SIZE,
            "window_ms": args.window_ms,
            "requests_per_client": args.requests,
        }
        import torch

        torch.set_num_threads(args.threads)
        result["serialisation"] = serialisation(policy, args.serialisation_iters)
        print(f"serialisation: {result['serialisation']}", file=sys.stderr, flush=True)

        servers = {
            "unbatched": Server(policy, args.threads, "--max-batch", "1"),
            "batched": Server(policy, args.threads, "--batch-window-ms", str(args.window_ms), "--max-batch", "16"),
        }
        try:
            with PolicyClient(servers["batched"].url) as probe:
                meta = probe.metadata
            observations = [protocol.encode_observation(observation(meta["cameras"], meta["state_dim"], i)) for i in range(16)]
            rows = []
            for k, n in enumerate(args.clients):
                row = {"clients": n}
                order = list(servers) if k % 2 == 0 else list(servers)[::-1]  # neither side always goes first
                for name in order:
                    row[name] = load(servers[name].url, n, args.requests, observations)
                row["throughput_ratio"] = row["batched"]["requests_per_s"] / row["unbatched"]["requests_per_s"]
                rows.append(row)
                print(f"clients {n}: {row}", file=sys.stderr, flush=True)
            result["rows"] = rows
            result["load_average_at_end"] = os.getloadavg()[0]
        finally:
            for server in servers.values():
                server.close()
    write_json(args.json, result)
    print(table(result))


def table(result: dict) -> str:
    lines = [
        "| clients | unbatched req/s | p50 ms | p99 ms | batched req/s | p50 ms | p99 ms | mean batch | batched / unbatched |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        u, b = r["unbatched"], r["batched"]
        lines.append(
            f"| {r['clients']} | {u['requests_per_s']:.2f} | {u['p50_ms']:.0f} | {u['p99_ms']:.0f} "
            f"| {b['requests_per_s']:.2f} | {b['p50_ms']:.0f} | {b['p99_ms']:.0f} "
            f"| {b['mean_batch_size']:.2f} | {r['throughput_ratio']:.2f} |"
        )
    s = result["serialisation"]
    lines.append(
        f"\nload average {result['load_average_at_start']:.1f} at the start, {result['load_average_at_end']:.1f} at the end; "
        f"torch threads {result['torch_threads']}"
    )
    lines.append(
        f"serialisation of a two-camera {result['image_px']} px observation ({s['message_bytes']} bytes): "
        f"pack+unpack+decode {s['pack_unpack_decode_ms']:.2f} ms, forward {s['forward_ms']:.1f} ms, ratio {s['ratio']:.4f}"
    )
    lines.append(
        f"forward per observation in process: batch 1 {s['forward_ms_per_observation_batch1']:.1f} ms, "
        f"batch 8 {s['forward_ms_per_observation_batch8']:.1f} ms "
        f"(ratio {s['batch8_over_batch1_per_observation']:.2f}: what batching can save at most)"
    )
    return "\n".join(lines)


if __name__ == "__main__":
    main()

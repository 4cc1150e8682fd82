"""Training step time of the small policy with the geometric module against without it, same run.

    python -m benchmarks.bench_train_step [--recipe trainer/recipes/small_cpu.json] [--steps 20] \
        [--threads 1] [--cache PATH] [--json PATH]

Three variants of the same policy train side by side on the same batch, one step each in turn
(so machine noise hits all alike): `plain` (no geometric module, action loss only), `geometry`
(ray embedding + frame attention + cross-view PRoPE attention, action loss only) and `full`
(geometry plus the training-only point head and the gated distillation loss, i.e. a G3VLA training
step). A step is forward, backward and AdamW update. Reported: the median wall and CPU time per
step of each variant and the ratios to `plain`; the headline ratio is geometry / plain (target: at
most 1.15, i.e. the geometric module adds at most 15% to a step). CPU time is the robust figure on
a shared machine: with one torch thread it does not count time spent waiting for a core. The batch
is random data of the recipe's shapes unless --cache gives a cache to read one from (step time does
not depend on the values).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path

import torch

from benchmarks.report import write_json
from trainer.data_spec import DataSpec
from trainer.losses import action_loss, gated_distillation_loss
from trainer.policies import build_policy
from trainer.recipe import DEFAULT_RECIPE, load_recipe

SIZE = 224


def random_batch(spec: DataSpec, batch_size: int, text_length: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    v, t = spec.num_views, spec.chunk_size
    K = torch.tensor([[190.0, 0, 112.0], [0, 190.0, 112.0], [0, 0, 1]]).expand(batch_size, v, 3, 3).clone()
    c2w = torch.eye(4).expand(batch_size, v, 4, 4).clone()
    c2w[..., :3, 3] = torch.randn(batch_size, v, 3, generator=g)
    targets = torch.randn(batch_size, v, 4, SIZE, SIZE, generator=g).half()
    targets[:, :, 3] = 20.0  # every pixel passes the gate
    return {
        "rgb": torch.randint(0, 256, (batch_size, v, 3, SIZE, SIZE), generator=g, dtype=torch.uint8),
        "targets": targets,
        "K": K,
        "c2w": c2w,
        "valid": torch.ones(batch_size, v, dtype=torch.bool),
        "state": torch.randn(batch_size, spec.state_dim, generator=g),
        "actions": torch.randn(batch_size, t, spec.action_dim, generator=g),
        "action_is_pad": torch.zeros(batch_size, t, dtype=torch.bool),
        "tokens": torch.randint(1, 257, (batch_size, text_length), generator=g),
        "token_mask": torch.ones(batch_size, text_length, dtype=torch.bool),
    }


def cache_batch(cache: Path, recipe, batch_size: int) -> tuple[DataSpec, dict[str, torch.Tensor]]:
    from trainer.data import CacheTrainingDataset
    from trainer.text import ByteTokenizer

    data = CacheTrainingDataset(cache, chunk_size=recipe.chunk_size)
    data.tokenizer = ByteTokenizer(recipe.small.text_length)
    rows = data.rows[torch.randperm(len(data.rows), generator=torch.Generator().manual_seed(0))[:batch_size].numpy()]
    return data.spec, data.__getitems__(rows.tolist())


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", type=Path, default=DEFAULT_RECIPE["small"])
    parser.add_argument("--cache", type=Path, default=None, help="read the batch from this cache (default: random data)")
    parser.add_argument("--batch-size", type=int, default=None, help="default: the recipe's")
    parser.add_argument("--steps", type=int, default=20, help="measured steps per variant")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: CPU time is robust to other load)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    recipe = load_recipe(args.recipe)
    if recipe.policy != "small":
        parser.error("this benchmark measures the small policy")
    batch_size = args.batch_size or recipe.batch_size
    if args.cache is not None:
        spec, batch = cache_batch(args.cache, recipe, batch_size)
    else:
        spec = DataSpec(cameras=("agentview", "wrist"), state_dim=8, action_dim=7, chunk_size=recipe.chunk_size, image_size=SIZE, fps=10)
        batch = random_batch(spec, batch_size, recipe.small.text_length)

    variants = {}
    for name, enabled, points in (("plain", False, False), ("geometry", True, False), ("full", True, True)):
        torch.manual_seed(0)
        r = dataclasses.replace(recipe, geometry=dataclasses.replace(recipe.geometry, enabled=enabled))
        policy = build_policy(r, spec)
        policy.train()
        if not points:
            policy.point_head = None  # not built into the step, not in the optimiser
        params = [p for p in policy.parameters()]
        variants[name] = (policy, torch.optim.AdamW(params, lr=1e-4), points)

    def step(policy, optimizer, points: bool) -> None:
        out = policy(batch, with_points=points)
        loss = action_loss(out.action_errors, batch["action_is_pad"]) + (
            gated_distillation_loss(out.points, batch["targets"], batch["valid"]) if points else 0.0
        )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    wall: dict[str, list[float]] = {n: [] for n in variants}
    cpu: dict[str, list[float]] = {n: [] for n in variants}
    for i in range(args.warmup + args.steps):
        for name, (policy, optimizer, points) in variants.items():
            w0, c0 = time.perf_counter(), time.process_time()
            step(policy, optimizer, points)
            if i >= args.warmup:
                wall[name].append(time.perf_counter() - w0)
                cpu[name].append(time.process_time() - c0)

    med = {n: {"wall_s": statistics.median(wall[n]), "cpu_s": statistics.median(cpu[n])} for n in variants}
    params = {n: sum(p.numel() for p in v[0].parameters()) for n, v in variants.items()}
    result = {
        "recipe": recipe.name,
        "batch_size": batch_size,
        "views": spec.num_views,
        "threads": args.threads,
        "steps": args.steps,
        "data": str(args.cache) if args.cache else "random",
        "params": params,
        "median": med,
        "ratio": med["geometry"]["cpu_s"] / med["plain"]["cpu_s"],
        "ratio_wall": med["geometry"]["wall_s"] / med["plain"]["wall_s"],
        "ratio_full": med["full"]["cpu_s"] / med["plain"]["cpu_s"],
        "ratio_full_wall": med["full"]["wall_s"] / med["plain"]["wall_s"],
        "torch": torch.__version__,
    }
    print(
        f"small policy training step, recipe {recipe.name}, batch {batch_size} x {spec.num_views} views, "
        f"{args.threads} thread(s), median of {args.steps} interleaved steps\n"
    )
    print("| plain ms (cpu / wall) | +geometry ms | geometry / plain (cpu / wall) | +geometry +point head ms | full / plain (cpu / wall) |")
    print("|---:|---:|---:|---:|---:|")
    ms = {n: f"{1e3 * med[n]['cpu_s']:.0f} / {1e3 * med[n]['wall_s']:.0f}" for n in med}
    print(
        f"| {ms['plain']} | {ms['geometry']} | {result['ratio']:.3f} / {result['ratio_wall']:.3f} | {ms['full']} "
        f"| {result['ratio_full']:.3f} / {result['ratio_full_wall']:.3f} |"
    )
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()

"""The training loop: L = lambda_act L_act + lambda_distill L_distill over the recipe's stages.

Reads top to bottom: open the data (which validates the cache and its dataset), build the policy,
find where to start (fresh, or the latest checkpoint with --resume), then for each stage freeze
per the curriculum, make a fresh AdamW and a loader for the stage's global steps, and step. Every
step's randomness (flow-matching noise and time) is seeded by (seed, global step), and the batch
of a step is a function of (seed, global step) too, so a resumed run repeats an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from cache_schemas.errors import G3VLAError
from trainer.checkpoint import (
    checkpoint_dir,
    latest_checkpoint,
    load_optimizer,
    load_weights,
    prune_checkpoints,
    read_state,
    save_checkpoint,
)
from trainer.curriculum import make_optimizer, set_trainable
from trainer.data import CacheTrainingDataset, make_loader
from trainer.losses import gated_distillation_loss
from trainer.metrics import MetricsLog, plot_losses
from trainer.policies import build_policy
from trainer.policy_file import POLICY_FILE, policy_metadata, save_policy
from trainer.recipe import Recipe
from trainer.schedule import learning_rate


@dataclass(frozen=True)
class RunConfig:
    cache: Path
    out: Path
    recipe: Recipe
    dataset: Path | None = None  # where the cache's dataset lives now, if it moved
    resume: bool = False
    device: str = "auto"
    allow_incomplete: bool = False
    progress: bool = True
    stop_after: int | None = None  # stop once this many steps are done (an interruption, for tests)
    threads: int | None = None  # torch threads on a CPU; None: the cores not taken by loader workers


@dataclass(frozen=True)
class StartPoint:
    stage_index: int = 0
    stage_step: int = 0  # steps of that stage already done
    checkpoint: Path | None = None


@dataclass
class RunResult:
    out: Path
    steps: int
    finished: bool
    records: list[dict]
    seconds: float


def train(run: RunConfig) -> RunResult:
    t_start = time.perf_counter()
    recipe = run.recipe
    device = resolve_device(run.device)
    if device.type == "cpu":
        # More compute threads than free cores makes OpenMP wait at every barrier (ten times slower
        # here with 2 threads beside one loader worker on 2 cores).
        torch.set_num_threads(run.threads or max(1, len(os.sched_getaffinity(0)) - recipe.workers))

    # 1. Data: the cache joined with its LeRobot dataset (every consistency check happens here).
    data = CacheTrainingDataset(run.cache, chunk_size=recipe.chunk_size, dataset_root=run.dataset, allow_incomplete=run.allow_incomplete)

    # 2. The policy, seeded, and its tokenizer for the data side.
    torch.manual_seed(recipe.seed)
    policy = build_policy(recipe, data.spec).to(device)
    data.tokenizer = policy.tokenizer
    policy.train()

    # 3. Where to start.
    start = resume_point(run, data) if run.resume else fresh_start(run)
    if start.checkpoint is not None:
        load_weights(policy, start.checkpoint)
    first_step = sum(s.steps for s in recipe.stages[: start.stage_index]) + start.stage_step
    metrics = MetricsLog(run.out / "metrics.jsonl", keep_until=first_step if run.resume else None)

    # 4. The stages.
    offset = sum(s.steps for s in recipe.stages[: start.stage_index])
    global_step = first_step
    for si in range(start.stage_index, len(recipe.stages)):
        stage = recipe.stages[si]
        begin = start.stage_step if si == start.stage_index else 0
        if si > start.stage_index and si > 0 and recipe.stages[si - 1].steps > 0:
            load_weights(policy, checkpoint_dir(run.out, offset))  # stage 2 from stage 1's checkpoint
        params = set_trainable(policy, stage)
        names = [n for n, _ in params]
        optimizer = make_optimizer(params, recipe)
        if begin > 0 and start.checkpoint is not None and si == start.stage_index:
            load_optimizer(optimizer, names, start.checkpoint)
        loader = make_loader(
            data, batch_size=recipe.batch_size, seed=recipe.seed, start=offset + begin, stop=offset + stage.steps,
            workers=recipe.workers, pin_memory=device.type == "cuda",
        )
        bar = tqdm(total=stage.steps, initial=begin, desc=f"stage {si + 1}/{len(recipe.stages)} ({stage.name})", file=sys.stderr, disable=not run.progress, dynamic_ncols=True)
        t_last = time.perf_counter()
        for k, batch in enumerate(loader, start=begin):
            lr = learning_rate(k, warmup=stage.warmup, total=stage.steps, peak=recipe.peak_lr, end=recipe.end_lr)
            for group in optimizer.param_groups:
                group["lr"] = lr
            torch.manual_seed(step_seed(recipe.seed, global_step))
            batch = {key: value.to(device, non_blocking=True) for key, value in batch.items()}

            with autocast(device, recipe.precision):
                out = policy(batch, with_points=stage.lambda_distill > 0)
                loss_act = out.loss_act.float()
                loss_distill = gated_distillation_loss(out.points, batch["targets"], batch["valid"], tau=data.tau) if out.points is not None else torch.zeros((), device=device)
                loss = stage.lambda_act * loss_act + stage.lambda_distill * loss_distill
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_([p for _, p in params], recipe.grad_clip)
            optimizer.step()
            global_step += 1

            now = time.perf_counter()
            if global_step % recipe.log_every == 0 or k == stage.steps - 1:  # .item() waits for the device: only here
                record = {"step": global_step, "stage": si + 1, "stage_step": k + 1, "loss": loss.item(), "loss_act": loss_act.item(),
                          "loss_distill": loss_distill.item(), "lr": lr, "grad_norm": grad_norm.item(), "step_time_s": round(now - t_last, 4)}
                metrics.log(record)
                bar.set_postfix(loss=f"{record['loss']:.4f}", act=f"{record['loss_act']:.4f}", distill=f"{record['loss_distill']:.4f}", refresh=False)
            t_last = now
            bar.update(1)
            stage_done = k == stage.steps - 1
            if stage_done or global_step % recipe.checkpoint_every == 0:
                path = save_checkpoint(
                    checkpoint_dir(run.out, global_step), policy, optimizer, names,
                    {"global_step": global_step, "stage_index": si, "stage_step": k + 1, "stage_complete": stage_done,
                     "recipe": recipe.as_dict(), "cache": str(Path(run.cache).resolve()), "dataset_fingerprint": data.attrs["dataset"]["fingerprint"]},
                )
                prune_checkpoints(run.out, keep=path)
            if run.stop_after is not None and global_step >= run.stop_after:
                bar.close()
                return RunResult(run.out, global_step, False, metrics.records, time.perf_counter() - t_start)
        bar.close()
        offset += stage.steps

    # 5. Inference weights (no point head) and the loss plot.
    save_policy(run.out / POLICY_FILE, policy, policy_metadata(recipe, data, policy))
    if metrics.records:
        plot_losses(metrics.records, run.out / "loss.png", title=f"{recipe.name}: {recipe.policy} on {'/'.join(Path(run.cache).resolve().parts[-2:])}")
    return RunResult(run.out, global_step, True, metrics.records, time.perf_counter() - t_start)


def fresh_start(run: RunConfig) -> StartPoint:
    if latest_checkpoint(run.out) is not None:
        raise G3VLAError(f"{run.out} already holds a run; pass --resume to continue it, or choose another --out")
    run.out.mkdir(parents=True, exist_ok=True)
    return StartPoint()


def resume_point(run: RunConfig, data: CacheTrainingDataset) -> StartPoint:
    path = latest_checkpoint(run.out)
    if path is None:
        run.out.mkdir(parents=True, exist_ok=True)
        return StartPoint()  # nothing to resume: start
    state = read_state(path)
    saved, now = state["recipe"], run.recipe.as_dict()
    ignore = {"workers", "log_every", "checkpoint_every"}  # do not change what is computed
    differs = sorted(k for k in now if k not in ignore and saved.get(k) != now[k])
    if differs:
        raise G3VLAError(f"cannot resume {run.out}: its run used another recipe (differs in {', '.join(differs)})")
    if state["dataset_fingerprint"] != data.attrs["dataset"]["fingerprint"]:
        raise G3VLAError(f"cannot resume {run.out}: its run trained on a cache of another dataset")
    si, k = state["stage_index"], state["stage_step"]
    if k >= run.recipe.stages[si].steps:  # that stage is finished: the next one starts from it
        si, k = si + 1, 0
        if si >= len(run.recipe.stages):
            si, k = len(run.recipe.stages), 0
    return StartPoint(stage_index=si, stage_step=k, checkpoint=path)


def step_seed(seed: int, global_step: int) -> int:
    return (seed * 1_000_003 + global_step) % (2**63)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise G3VLAError("--device cuda asked for, but no CUDA device is available")
    return device


def autocast(device: torch.device, precision: str):
    """bf16 autocast on a CUDA device that supports it; float32 elsewhere (the CPU)."""
    if precision == "bf16" and device.type == "cuda" and torch.cuda.is_bf16_supported():
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


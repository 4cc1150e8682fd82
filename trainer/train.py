"""The training loop: L = lambda_act L_act + lambda_distill L_distill over the recipe's stages.

Reads top to bottom: `train` opens the data (which validates the cache and its dataset), builds
the policy, finds where to start (fresh, or the latest checkpoint with --resume), runs each stage
and saves the inference weights, only for a run that finished; `run_stage` freezes per the
curriculum, wraps the policy for the ranks (DDP, distributed.py), makes a fresh AdamW and a loader
for the stage's global steps, and steps; `train_step` is one optimiser step over the micro-batches
of the global batch, refused (NonFiniteStep: the run stops, its last checkpoint kept) when its
loss or gradient is not finite. Every step's randomness (flow-matching noise and time, image
shifts) is drawn for the whole global batch from (seed, global step) and sliced by position, and
the batch of a step is a function of (seed, global step) too, so a resumed run repeats an
uninterrupted one, and a run on W ranks x A accumulation steps computes what one rank does on the
whole batch. Rank 0 alone logs, checkpoints and writes the policy.
"""

from __future__ import annotations

import itertools
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from cache_schemas.errors import G3VLAError
from trainer.augment import apply_shift, draw_offsets
from trainer.checkpoint import (
    checkpoint_dir,
    full_state_dict,
    latest_checkpoint,
    load_optimizer,
    load_weights,
    prune_checkpoints,
    read_state,
    save_checkpoint,
)
from trainer.curriculum import make_optimizer, set_trainable
from trainer.data import CacheTrainingDataset, make_loader
from trainer.data_spec import DataSpec
from trainer.device import autocast, resolve_device
from trainer.distributed import (
    Ranks,
    all_sum,
    barrier,
    end_group,
    gradient_sync,
    local_tensor,
    rank_device,
    ranks_from_env,
    shard,
    start_group,
    wrap,
)
from trainer.losses import DISTILL_EPS, distillation_gate, gated_distillation_sum, kept_steps, pooled_targets
from trainer.metrics import MetricsLog, plot_losses
from trainer.policies import G3Policy, build_policy
from trainer.policies.base import inference_weights
from trainer.policy_file import POLICY_FILE, policy_metadata, write_policy_file
from trainer.recipe import RUN_ONLY_RECIPE_KEYS, Recipe, Stage, recipe_from_dict
from trainer.schedule import learning_rate


@dataclass(frozen=True)
class TrainRunConfig:
    cache: Path
    out: Path
    recipe: Recipe
    dataset: Path | None = None  # where the cache's dataset lives now, if it moved
    resume: bool = False
    device: str = "auto"
    allow_incomplete: bool = False
    progress: bool = True
    stop_after: int | None = None  # stop once this many steps are done (an interruption, for tests)
    fsdp: bool = False  # shard parameters, gradients and optimiser state over the ranks (FSDP), when there are several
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


def train(run: TrainRunConfig) -> RunResult:
    """One rank's part of the run: the whole of it without torchrun or --nproc."""
    ranks = ranks_from_env()
    ranks.share(run.recipe.batch_size, run.recipe.grad_accum)  # a batch that does not divide: refused before anything starts
    device = rank_device(resolve_device(run.device), ranks)
    set_cpu_threads(device, run.threads, run.recipe.workers, ranks.local_world)
    started = start_group(ranks, device)
    try:
        return train_rank(run, ranks, device)
    finally:
        if started:
            end_group()


def train_rank(run: TrainRunConfig, ranks: Ranks, device: torch.device) -> RunResult:
    t_start = time.perf_counter()
    recipe = run.recipe

    # 1. Data: the cache joined with its LeRobot dataset (every consistency check happens here).
    data = open_data(run)

    # 2. The policy, seeded, and its tokenizer for the data side.
    torch.manual_seed(recipe.seed)
    policy = build_policy(recipe, data.spec).to(device)
    data.tokenizer = policy.tokenizer
    policy.train()

    # 3. Where to start: fresh, or the latest checkpoint (its weights, and its stage and step).
    start = resume_point(run, data) if run.resume else fresh_start(run, ranks)
    barrier()  # every rank has checked --out before rank 0 writes into it
    if start.checkpoint is not None:
        load_weights(policy, start.checkpoint)
    if run.fsdp and ranks.distributed:
        shard(policy, policy.shard_units())
    step = stage_offset(recipe, start.stage_index) + start.stage_step
    metrics = MetricsLog(run.out / "metrics.jsonl", keep_until=step if run.resume else None) if ranks.is_main else None

    # 4. The stages, each from where the previous one left the weights in memory.
    for si in range(start.stage_index, len(recipe.stages)):
        resumed = start.checkpoint if si == start.stage_index and start.stage_step > 0 else None
        step = run_stage(run, policy, data, device, ranks, si, step, resumed, metrics)
        if run.stop_after is not None and step >= run.stop_after:
            return RunResult(run.out, step, False, metrics.records if metrics else [], time.perf_counter() - t_start)

    # 5. Inference weights (no point head) and the loss plot, from rank 0.
    save_policy(run.out / POLICY_FILE, run.recipe, data, policy, ranks)
    if not ranks.is_main:
        return RunResult(run.out, step, True, [], time.perf_counter() - t_start)
    if metrics.records:
        plot_losses(
            metrics.records,
            run.out / "loss.png",
            title=f"{recipe.name}: {recipe.policy} on {'/'.join(Path(run.cache).resolve().parts[-2:])}",
        )
    return RunResult(run.out, step, True, metrics.records, time.perf_counter() - t_start)


def run_stage(
    run: TrainRunConfig,
    policy: G3Policy,
    data: CacheTrainingDataset,
    device: torch.device,
    ranks: Ranks,
    si: int,
    step: int,
    resumed: Path | None,
    metrics: MetricsLog | None,
) -> int:
    """Global steps [step, end of stage si); `resumed` is the checkpoint whose optimiser state
    continues a stage begun earlier. Returns the global step reached (early with --stop-after)."""
    recipe, stage = run.recipe, run.recipe.stages[si]
    first = stage_offset(recipe, si)  # global step of the stage's first step
    params = set_trainable(policy, stage)
    names = [n for n, _ in params]
    model = wrap(policy, ranks, device)
    optimizer = make_optimizer(params, recipe)
    if resumed is not None:
        load_optimizer(optimizer, names, resumed, policy)
    loader = make_loader(
        data,
        batch_size=recipe.batch_size,
        seed=recipe.seed,
        start=step,
        stop=first + stage.steps,
        workers=recipe.workers,
        pin_memory=device.type == "cuda",
        ranks=ranks,
        accum=recipe.grad_accum,
    )
    bar = tqdm(
        total=stage.steps,
        initial=step - first,
        desc=f"stage {si + 1}/{len(recipe.stages)} ({stage.name})",
        file=sys.stderr,
        disable=not (run.progress and ranks.is_main),
        dynamic_ncols=True,
    )
    t_last = time.perf_counter()
    for micro_batches in itertools.batched(loader, recipe.grad_accum):
        k = step - first  # step within the stage
        lr = learning_rate(k, warmup=stage.warmup, total=stage.steps, peak=recipe.peak_lr, end=recipe.end_lr)
        try:
            draws = step_draws(policy, recipe, step, data.spec)
            losses = train_step(model, optimizer, params, micro_batches, draws, device, ranks, recipe, stage, lr, data.tau)
        except NonFiniteStep as exc:
            bar.close()
            kept = latest_checkpoint(run.out)
            raise NonFiniteStep(
                f"step {step + 1} of {run.out}: {exc}; training stopped before applying it, "
                f"{f'the last checkpoint {kept} is kept' if kept else 'no checkpoint was saved'} and no policy was written"
            ) from None
        step += 1
        stage_done = k == stage.steps - 1
        now = time.perf_counter()
        if metrics is not None and (step % recipe.log_every == 0 or stage_done):  # .item() waits for the device: only here
            record = {
                "step": step,
                "stage": si + 1,
                "stage_step": k + 1,
                **{name: v.item() for name, v in losses.items()},
                "lr": lr,
                "step_time_s": round(now - t_last, 4),
            }
            metrics.log(record)
            bar.set_postfix(
                loss=f"{record['loss']:.4f}", act=f"{record['loss_act']:.4f}", distill=f"{record['loss_distill']:.4f}", refresh=False
            )
        t_last = now
        bar.update(1)
        if stage_done or step % recipe.checkpoint_every == 0:
            path = save_checkpoint(
                checkpoint_dir(run.out, step),
                policy,
                optimizer,
                names,
                {
                    "global_step": step,
                    "stage_index": si,
                    "stage_step": k + 1,
                    "stage_complete": stage_done,
                    "recipe": recipe.as_dict(),
                    "cache": str(Path(run.cache).resolve()),
                    "dataset_fingerprint": data.attrs["dataset"]["fingerprint"],
                },
                ranks,
            )
            if ranks.is_main:
                prune_checkpoints(run.out, keep=path)
        if run.stop_after is not None and step >= run.stop_after:
            break
    bar.close()
    return step


def step_draws(policy: G3Policy, recipe: Recipe, step: int, spec: DataSpec) -> dict[str, torch.Tensor]:
    """The random draws of global step `step` for every position of its global batch, on the CPU,
    from (seed, step) alone: flow-matching noise and time, then the image shifts."""
    torch.manual_seed(step_seed(recipe.seed, step))  # seeds the devices' generators too
    draws = policy.flow_draws(recipe.batch_size)
    if recipe.augment_shift > 0:
        factor = spec.image_size // policy.point_head.output_size  # shifts move the pooled targets by whole pixels
        draws["offsets"] = draw_offsets(recipe.batch_size, spec.num_views, recipe.augment_shift, factor)
    return draws


def prepare_batch(
    batch: dict, draws: dict[str, torch.Tensor], first: int, policy: G3Policy, device: torch.device
) -> dict[str, torch.Tensor]:
    """A micro-batch on the device with its slice [first, first + n) of the step's draws: targets
    pooled to the point head's grid, images shifted, noise and time attached."""
    n = len(batch["index"])
    part = {key: value[first : first + n] for key, value in draws.items()}
    batch = {key: value.to(device, non_blocking=True) for key, value in batch.items()}
    if "targets" in batch:
        batch["targets"] = pooled_targets(batch["targets"], policy.point_head.output_size)
    if "offsets" in part:
        batch = apply_shift(batch, part["offsets"])
    return {**batch, "noise": part["noise"].to(device), "time": part["time"].to(device)}


def train_step(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    params: list,
    micro_batches: tuple[dict, ...],
    draws: dict[str, torch.Tensor],
    device: torch.device,
    ranks: Ranks,
    recipe: Recipe,
    stage: Stage,
    lr: float,
    tau: float,
) -> dict[str, torch.Tensor]:
    """One optimiser step of lambda_act L_act + lambda_distill L_distill over the global batch: this
    rank's micro-batches, each loss a sum over the global batch's count (counted, and all-reduced,
    before any forward pass), so the gradients that accumulate and that DDP averages over the ranks
    (hence the factor world size) are the global batch's."""
    policy = model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model
    for group in optimizer.param_groups:
        group["lr"] = lr
    with_points = stage.lambda_distill > 0
    batches = [
        prepare_batch(b, draws, ranks.first_position(recipe.batch_size, recipe.grad_accum, a), policy, device)
        for a, b in enumerate(micro_batches)
    ]
    keeps = [kept_steps(b["action_is_pad"]) for b in batches]
    gates = [distillation_gate(b["targets"], b["valid"], tau) if with_points else None for b in batches]
    counts = all_sum(
        torch.stack([sum(k.sum() for k in keeps), sum(g.sum().float() for g in gates) if with_points else torch.zeros((), device=device)])
    )
    act_count, distill_count = counts[0].clamp_min(1.0), counts[1] + DISTILL_EPS
    sums = torch.zeros(2, device=device)  # this rank's action and distillation sums, for the logged losses
    optimizer.zero_grad(set_to_none=True)
    for a, batch in enumerate(batches):
        last = a == len(batches) - 1
        with gradient_sync(model, on=last):  # gradients cross the ranks once, after the last
            with autocast(device, recipe.precision):
                out = model(batch, with_points=with_points)
                act = (out.action_errors.float() * keeps[a]).sum()
                distill = gated_distillation_sum(out.points, batch["targets"], gates[a]) if with_points else torch.zeros((), device=device)
                loss = ranks.world * (stage.lambda_act * act / act_count + stage.lambda_distill * distill / distill_count)
            loss.backward()
        sums += torch.stack([act.detach(), distill.detach()])
    sums = all_sum(sums)
    loss_act, loss_distill = sums[0] / act_count, sums[1] / distill_count
    grad_norm = local_tensor(torch.nn.utils.clip_grad_norm_([p for _, p in params], recipe.grad_clip))
    check_finite(loss_act, loss_distill, grad_norm)
    optimizer.step()
    loss = stage.lambda_act * loss_act + stage.lambda_distill * loss_distill
    return {"loss": loss, "loss_act": loss_act, "loss_distill": loss_distill, "grad_norm": grad_norm}


class NonFiniteStep(G3VLAError):
    """A step's loss or gradient is NaN or infinite: the run must stop rather than train on it."""


def check_finite(loss_act: torch.Tensor, loss_distill: torch.Tensor, grad_norm: torch.Tensor) -> None:
    """Raise NonFiniteStep before a step with a non-finite loss or gradient norm is applied. The one
    device sync per step this costs is a scalar, small beside a step."""
    values = torch.stack([loss_act.detach().float(), loss_distill.detach().float(), grad_norm.detach().float()])
    if not bool(torch.isfinite(values).all()):
        act, distill, norm = values.tolist()
        raise NonFiniteStep(f"non-finite loss or gradient (action loss {act}, distillation loss {distill}, gradient norm {norm})")


def open_data(run: TrainRunConfig) -> CacheTrainingDataset:
    """The run's cache joined with its dataset, as training and every export of the run read it."""
    return CacheTrainingDataset(
        run.cache,
        chunk_size=run.recipe.chunk_size,
        dataset_root=run.dataset,
        allow_incomplete=run.allow_incomplete,
        blind=run.recipe.blind,
        stateless=run.recipe.stateless,
    )


def save_policy(path: Path, recipe: Recipe, data: CacheTrainingDataset, policy: G3Policy, ranks: Ranks = Ranks()) -> None:
    """The one policy export: `path` (trainer/policy_file.py) holds everything inference needs (no
    point head), written whole by rank 0 (every rank takes part in gathering a sharded policy). A
    run's end and its checkpoints (checkpoint_policy) are exported by it alike."""
    tensors = inference_weights(full_state_dict(policy))
    if ranks.is_main:
        write_policy_file(path, tensors, policy_metadata(recipe, data, policy))


def checkpoint_policy(run: TrainRunConfig, step: int, out: Path) -> Path:
    """`out`: the policy file of the run's checkpoint at `step` (the policy its recipe builds, with
    that checkpoint's weights), so a run can be evaluated part-way; the trainer prunes periodic
    checkpoints, so this is written before training goes on past it."""
    checkpoint = checkpoint_dir(run.out, step)
    if not checkpoint.is_dir():
        raise G3VLAError(f"{run.out} has no checkpoint at step {step} to evaluate (the trainer pruned it, or never saved it)")
    data = open_data(run)
    policy = build_policy(run.recipe, data.spec)
    data.tokenizer = policy.tokenizer
    load_weights(policy, checkpoint)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_policy(out, run.recipe, data, policy)
    return out


def stage_offset(recipe: Recipe, stage_index: int) -> int:
    """Global step at which stage `stage_index` begins."""
    return sum(s.steps for s in recipe.stages[:stage_index])


def set_cpu_threads(device: torch.device, threads: int | None, workers: int, local_ranks: int = 1) -> None:
    if device.type == "cpu":
        # More compute threads than free cores makes OpenMP wait at every barrier (ten times slower
        # here with 2 threads beside one loader worker on 2 cores); ranks on one machine share its cores.
        torch.set_num_threads(threads or max(1, len(os.sched_getaffinity(0)) // local_ranks - workers))


def fresh_start(run: TrainRunConfig, ranks: Ranks) -> StartPoint:
    if latest_checkpoint(run.out) is not None:
        raise G3VLAError(f"{run.out} already holds a run; pass --resume to continue it, or choose another --out")
    if ranks.is_main:
        run.out.mkdir(parents=True, exist_ok=True)
    return StartPoint()


def resume_point(run: TrainRunConfig, data: CacheTrainingDataset) -> StartPoint:
    path = latest_checkpoint(run.out)
    if path is None:
        run.out.mkdir(parents=True, exist_ok=True)
        return StartPoint()  # nothing to resume: start
    state = read_state(path)
    # The saved recipe with today's defaults filled in, so a field added since it was saved reads as its default.
    saved, now = recipe_from_dict(state["recipe"], f"{path} (recipe)").as_dict(), run.recipe.as_dict()
    differs = sorted(k for k in now if k not in RUN_ONLY_RECIPE_KEYS and saved.get(k) != now[k])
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

"""`g3vla-train`: train a policy on a teacher cache under action + gated distillation loss.

Every user-facing failure is a one-line `error: ...` on stderr and exit status 1. Under torchrun
(`torchrun --nproc-per-node N -m trainer.cli ...`) every process is one rank of the run; `--nproc N`
starts N ranks on this machine itself.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click

from cache_schemas.errors import FiniteFloatRange, G3VLAError, OneLineCommand, exit_on_user_error

if TYPE_CHECKING:
    from trainer.train import RunResult, TrainRunConfig


@click.command(cls=OneLineCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--cache", "cache", type=click.Path(path_type=Path), required=True, help="Teacher cache (built by g3vla-cache build).")
@click.option("--policy", type=click.Choice(["small", "pi0"]), default=None, help="Policy (default: the recipe's; small without --recipe).")
@click.option(
    "--recipe",
    "recipe_file",
    type=click.Path(path_type=Path),
    default=None,
    help="Recipe JSON (default: trainer/recipes/small_cpu.json, or paper.json for pi0).",
)
@click.option("--stage1-steps", type=click.IntRange(min=0), default=None, help="Steps of stage 1 (geometry only).")
@click.option("--stage2-steps", type=click.IntRange(min=0), default=None, help="Steps of stage 2 (all parameters).")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None, help="Run folder (default: runs/<cache name>).")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its latest checkpoint.")
@click.option("--no-ray", is_flag=True, help="Ablation: no ray embedding.")
@click.option("--no-prope", is_flag=True, help="Ablation: cross-view attention without PRoPE's camera matrices.")
@click.option("--one-stage", is_flag=True, help="Ablation: skip stage 1; train all parameters from the start, for the steps of all stages.")
@click.option(
    "--pretrained",
    type=click.Path(path_type=Path),
    default=None,
    help="pi0: a LeRobot PI0 checkpoint folder (config.json, model.safetensors).",
)
@click.option(
    "--dataset", type=click.Path(path_type=Path), default=None, help="The cache's LeRobot dataset, if it moved from where the cache says."
)
@click.option("--batch-size", type=click.IntRange(min=1), default=None, help="Override the recipe's (global) batch size.")
@click.option("--grad-accum", type=click.IntRange(min=1), default=None, help="Micro-steps per optimiser step (default: the recipe's).")
@click.option(
    "--nproc",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Ranks (one per GPU; gloo on the CPU): processes on this machine, or Ray Train workers with --executor ray.",
)
@click.option(
    "--executor",
    type=click.Choice(["local", "ray"]),
    default="local",
    show_default=True,
    help="local: --nproc ranks on this machine; ray: --nproc Ray Train workers, on a cluster with --address.",
)
@click.option("--address", default=None, help="ray: the cluster to join (e.g. auto); default: a Ray started here.")
@click.option(
    "--gpus-per-worker", type=FiniteFloatRange(min=0), default=0, show_default=True, help="ray: GPUs of each worker (0: CPU workers)."
)
@click.option(
    "--fsdp", is_flag=True, help="Shard parameters, gradients and optimiser state over the ranks (FSDP); checkpoints are sharded."
)
@click.option("--workers", type=click.IntRange(min=0), default=None, help="DataLoader workers (default: the recipe's).")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Override the recipe's seed.")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda, cuda:N.")
@click.option("--threads", type=click.IntRange(min=1), default=None, help="torch threads on a CPU (default: cores minus loader workers).")
@click.option("--allow-incomplete", is_flag=True, help="Train on the finished shards of an incomplete cache.")
@click.option("--quiet", is_flag=True, help="No progress bars.")
@exit_on_user_error
def main(
    cache: Path,
    policy: str | None,
    recipe_file: Path | None,
    stage1_steps: int | None,
    stage2_steps: int | None,
    out: Path | None,
    resume: bool,
    no_ray: bool,
    no_prope: bool,
    one_stage: bool,
    pretrained: Path | None,
    dataset: Path | None,
    batch_size: int | None,
    grad_accum: int | None,
    nproc: int,
    executor: str,
    address: str | None,
    gpus_per_worker: float,
    fsdp: bool,
    workers: int | None,
    seed: int | None,
    device: str,
    threads: int | None,
    allow_incomplete: bool,
    quiet: bool,
) -> None:
    """Train under lambda_act L_act + lambda_distill L_distill with the two-stage curriculum; writes
    checkpoints, metrics.jsonl and loss.png to --out."""
    from trainer.recipe import DEFAULT_RECIPE, load_recipe, with_overrides
    from trainer.train import TrainRunConfig

    recipe = load_recipe(recipe_file if recipe_file is not None else DEFAULT_RECIPE[policy or "small"])
    if pretrained is not None and (policy or recipe.policy) != "pi0":
        raise G3VLAError("--pretrained is for --policy pi0")
    recipe = with_overrides(
        recipe,
        policy=policy,
        stage1_steps=stage1_steps,
        stage2_steps=stage2_steps,
        no_ray=no_ray,
        no_prope=no_prope,
        one_stage=one_stage,
        batch_size=batch_size,
        grad_accum=grad_accum,
        workers=workers,
        seed=seed,
        pretrained=pretrained,
    )
    out = out if out is not None else Path("runs") / Path(cache).name
    run = TrainRunConfig(
        cache=Path(cache),
        out=Path(out),
        recipe=recipe,
        dataset=dataset,
        resume=resume,
        device=device,
        allow_incomplete=allow_incomplete,
        progress=not quiet,
        threads=threads,
        fsdp=fsdp,
    )
    result = _launch(run, executor, nproc, gpus_per_worker, address)
    if result is None:
        return  # a rank other than 0: rank 0 reports
    first, last = (result.records[0], result.records[-1]) if result.records else ({}, {})
    if result.records:
        click.echo(
            f"trained {result.steps} steps in {result.seconds:.1f} s; loss {first['loss']:.4f} -> {last['loss']:.4f} "
            f"(distill {first['loss_distill']:.4f} -> {last['loss_distill']:.4f}, act {first['loss_act']:.4f} -> {last['loss_act']:.4f})",
            err=True,
        )
    click.echo(str(result.out))


def _launch(run: TrainRunConfig, executor: str, nproc: int, gpus_per_worker: float, address: str | None) -> RunResult | None:
    """The run on its ranks: this process alone, --nproc local ranks or Ray Train workers; rank 0's
    result (None on the other ranks under torchrun, since rank 0 reports)."""
    from trainer.distributed import Ranks, ranks_from_env
    from trainer.launch import run_local_ranks
    from trainer.train import train

    ranks = ranks_from_env()
    if executor == "ray" or nproc > 1:
        if ranks.distributed:
            raise G3VLAError("--nproc and --executor ray start their own ranks; under torchrun, leave them out")
        Ranks(world=nproc).share(run.recipe.batch_size, run.recipe.grad_accum)  # refused here, before any rank starts
        if executor == "ray":
            from trainer.ray_train import run_ray_ranks

            return run_ray_ranks(run, nproc, gpus_per_worker, address)
        return run_local_ranks(run, nproc)
    result = train(run)
    return result if ranks.is_main else None


if __name__ == "__main__":
    main()

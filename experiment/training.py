"""The training step: `trainer.train.train` on the variant's recipe, resumed from the run's latest
checkpoint (`resume=True`), in this process or as a Ray task with its GPUs. With
evaluation.checkpoints the run is trained up to each of those steps in turn (the trainer's
`stop_after`), and the checkpoint there is written out as a policy file before training goes on:
the trainer keeps only the latest periodic checkpoint."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from experiment.context import Context
from experiment.data_steps import CACHE
from experiment.steps import ExperimentStep

POLICIES = "policies"


def checkpoint_policy_path(run: Path, step: int) -> Path:
    return Path(run) / POLICIES / f"step_{step:07d}.safetensors"


def train_step(step: ExperimentStep, ctx: Context) -> None:
    args = (ctx.folder(step.key), ctx.dep_folder(step) / CACHE, Path(step.options["dataset_root"]), step.options["recipe"], step.inputs["checkpoints"], ctx.progress)
    if ctx.executor == "ray":
        ray = ctx.ray()
        task = ray.remote(num_gpus=ctx.num_gpus, num_cpus=1, max_retries=0)(train_run)
        ray.get(task.remote(*args))
    else:
        train_run(*args)


def train_run(out: Path, cache: Path, dataset: Path, recipe_dict: dict[str, Any], checkpoints: list[int], progress: bool) -> None:
    """Train the run in `out` to its end, writing the policy at each of `checkpoints` on the way."""
    from cache_schemas.errors import G3VLAError
    from experiment.checkpoint_policy import write_checkpoint_policy
    from trainer.checkpoint import checkpoint_dir, latest_checkpoint, read_state
    from trainer.recipe import recipe_from_dict
    from trainer.train import TrainRunConfig, train

    recipe = recipe_from_dict(recipe_dict)
    latest = latest_checkpoint(out)
    if latest is not None:
        print(f"resuming {out.name} from its checkpoint at step {read_state(latest)['global_step']}", file=sys.stderr)
    for k in checkpoints:
        policy = checkpoint_policy_path(out, k)
        if policy.is_file():
            continue
        latest = latest_checkpoint(out)
        if latest is None or read_state(latest)["global_step"] < k:
            train(TrainRunConfig(cache=cache, out=out, recipe=recipe, dataset=dataset, resume=True, progress=progress, stop_after=k))
        if not checkpoint_dir(out, k).is_dir():
            raise G3VLAError(f"{out} has no checkpoint at step {k} to evaluate (the trainer pruned it, or never saved it)")
        write_checkpoint_policy(checkpoint_dir(out, k), cache, dataset, recipe, policy)
    train(TrainRunConfig(cache=cache, out=out, recipe=recipe, dataset=dataset, resume=True, progress=progress))

"""`g3vla-train --executor ray --nproc N`: the same training function, one Ray Train worker a rank.

Ray Train's TorchTrainer starts N workers (each with --gpus-per-worker GPUs, or one CPU), joins
them in one torch process group (NCCL on GPUs, gloo otherwise) and sets torchrun's variables
(RANK, WORLD_SIZE, LOCAL_RANK, LOCAL_WORLD_SIZE) that `train` reads, so a rank computes exactly
what it computes under torchrun. The workers read the cache, its dataset and --out at the paths
given here: on a cluster (--address) every node needs them at the same paths, on a shared file
system, and a worker that does not see them stops the run with one line naming its node. Ray's
own run records go to OUT/ray.
"""

from __future__ import annotations

import dataclasses
import socket
import tempfile
from pathlib import Path

from cache_schemas.errors import G3VLAError
from runtime.ray_session import ray_session
from trainer.metrics import read_metrics
from trainer.train import RunResult, TrainRunConfig, train


def run_ray_ranks(run: TrainRunConfig, nproc: int, gpus_per_worker: float = 0, address: str | None = None) -> RunResult:
    from ray.train import RunConfig as RayRunConfig
    from ray.train import ScalingConfig
    from ray.train.torch import TorchTrainer

    out = run.out.resolve()  # the workers' working folders are Ray's own: every path absolute
    run = dataclasses.replace(run, cache=run.cache.resolve(), out=out, dataset=run.dataset.resolve() if run.dataset is not None else None)
    out.mkdir(parents=True, exist_ok=True)
    scaling = ScalingConfig(
        num_workers=nproc, use_gpu=gpus_per_worker > 0, resources_per_worker={"GPU": gpus_per_worker} if gpus_per_worker > 0 else {"CPU": 1}
    )
    with ray_session(address, log_to_driver=True) as ray:
        gpus = ray.cluster_resources().get("GPU", 0)
        if gpus_per_worker * nproc > gpus:  # Ray would wait for them without end
            raise G3VLAError(
                f"{nproc} worker(s) x --gpus-per-worker {gpus_per_worker} need {gpus_per_worker * nproc:g} GPUs; "
                f"the Ray cluster has {gpus:g}"
            )
        trainer = TorchTrainer(
            ray_rank,
            train_loop_config={"run": run},
            scaling_config=scaling,
            run_config=RayRunConfig(storage_path=str(out / "ray"), name="train"),
        )
        report = trainer.fit().metrics or {}
    if "error" in report:
        raise G3VLAError(report["error"])
    return RunResult(out, report["steps"], report["finished"], read_metrics(out / "metrics.jsonl"), report["seconds"])


def ray_rank(config: dict) -> None:
    """One worker: a rank of `train`, reporting its outcome (rank 0's is the run's)."""
    import ray.train

    run: TrainRunConfig = config["run"]
    try:
        check_shared_paths(run)
        result = train(run)
        report = {"steps": result.steps, "finished": result.finished, "seconds": result.seconds}
    except G3VLAError as exc:
        report = {"error": str(exc)}
    # Ray keeps the metrics of a report that carries a checkpoint: rank 0's (empty) one does.
    with tempfile.TemporaryDirectory() as empty:
        main = ray.train.get_context().get_world_rank() == 0
        ray.train.report(report, checkpoint=ray.train.Checkpoint.from_directory(empty) if main else None)


def check_shared_paths(run: TrainRunConfig) -> None:
    """Every path a rank reads where this node can see it, or one line naming the node."""
    paths = [("the cache", run.cache), ("--out's folder", run.out.parent)] + (
        [("--dataset", run.dataset)] if run.dataset is not None else []
    )
    for what, path in paths:
        if not Path(path).exists():
            raise G3VLAError(
                f"node {socket.gethostname()} does not see {what} at {path}: every node of the cluster needs the cache, "
                "its dataset and --out at the same paths (a shared file system)"
            )

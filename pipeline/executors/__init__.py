"""The executors of a build and their registry: the command line names one, `make_executor` makes it.

The registry lives here, above the executors, so that base.py (what they share) never imports the
classes built on it."""

from __future__ import annotations

from pipeline.build import BuildConfig
from pipeline.executors.base import PipelineExecutor

EXECUTORS = ("serial", "local", "ray")


def make_executor(
    name: str,
    config: BuildConfig,
    *,
    workers: int | None = None,
    batch_size: int | None = None,
    progress: bool = True,
    repair: bool = False,
    address: str | None = None,
    num_gpus_per_worker: float = 0.0,
) -> PipelineExecutor:
    """The executor the command line names: "serial" (this process), "local" (stage processes) or
    "ray" (a Ray cluster). Each is imported only when named: the Ray one imports Ray."""
    common = {"batch_size": batch_size, "progress": progress, "repair": repair}
    if name == "serial":
        from pipeline.executors.serial import SerialExecutor

        return SerialExecutor(config, **common)
    if name == "local":
        from pipeline.executors.local import LocalExecutor

        return LocalExecutor(config, workers=workers, **common)
    if name == "ray":
        from pipeline.executors.ray_data import RayDataExecutor

        return RayDataExecutor(config, workers=workers, address=address, num_gpus_per_worker=num_gpus_per_worker, **common)
    raise ValueError(f"unknown executor {name!r}; expected one of {', '.join(EXECUTORS)}")

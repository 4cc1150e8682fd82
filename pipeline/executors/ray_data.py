"""Ray executor: the build's steps as a Ray Data streaming pipeline, for clusters.

    todo records -> map_batches(step) for each step of pipeline/steps.py, in order

Each step runs in a pool of Ray actors: CPU steps one shard per call on a logical share of a CPU,
the teacher step (one actor per GPU, or one) on as many whole shards per call as fill its batch.
A Ray Data row is one shard's record in the record's codec (pipeline/record.py), so a shard stays
the unit of work and is written and marked done exactly as with the other executors. Ray Data
streams the shards through the pools with its own backpressure, so memory is bounded by its
object-store budget, not by the dataset. It restarts an actor that dies and retries its task
(actor fault tolerance is on by default); a shard's write is idempotent.
"""

from __future__ import annotations

import logging

import numpy as np

from cache_schemas.errors import G3VLAError
from pipeline.build import BuildConfig
from pipeline.executors.base import PipelineExecutor, Tally
from pipeline.record import ShardRecord
from pipeline.steps import Step
from runtime.ray_session import ray_session
from runtime.threads import one_core_per_process


class StepActor:
    """One step in a Ray actor: Ray Data columns -> records -> the step -> columns."""

    def __init__(self, step: Step):
        if not step.on_device:
            one_core_per_process()
        step.open()
        self.step = step

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        records = [ShardRecord.from_arrays({k: v[i] for k, v in batch.items()}) for i in range(len(batch["header"]))]
        return _columns([r.to_arrays() for r in self.step(records)])


def _columns(rows: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Rows of named arrays as batch columns: stacked where their shapes agree, else ragged."""
    out = {}
    for name in rows[0]:
        arrays = [row[name] for row in rows]
        if len({a.shape for a in arrays}) == 1:
            out[name] = np.stack(arrays)
        else:
            out[name] = np.empty(len(arrays), dtype=object)
            out[name][:] = arrays
    return out


class RayDataExecutor(PipelineExecutor):
    """Ray Data's streaming execution over a Ray cluster (without --address, a local instance)."""

    name = "ray"
    teacher_runs_here = False  # its actors may sit on GPU nodes this driver machine does not have

    def __init__(
        self, config: BuildConfig, workers: int | None = None, address: str | None = None, num_gpus_per_worker: float = 0.0, **options
    ):
        super().__init__(config, **options)
        self.workers, self.address, self.num_gpus_per_worker = workers, address, num_gpus_per_worker

    def run(self, todo: list[ShardRecord]) -> Tally:
        try:
            with ray_session(self.address) as ray:
                return self._run(ray, todo)
        except Exception as exc:
            # A shard's own error (bad input) is not retried: surface it as the user error it is.
            user = user_error(exc)
            if user is None:
                raise
            raise user from None

    def _run(self, ray, todo: list[ShardRecord]) -> Tally:
        import ray.data

        context = ray.data.DataContext.get_current()
        context.enable_progress_bars = False
        context.print_on_execution_start = False
        logging.getLogger("ray.data").setLevel(logging.ERROR)  # the build prints its own progress
        resources = ray.cluster_resources()
        cpus = int(resources.get("CPU", 1))
        workers = min(self.workers or cpus, len(todo))
        teachers = max(1, int(resources.get("GPU", 0) / self.num_gpus_per_worker)) if self.num_gpus_per_worker > 0 else 1
        cpu_steps = sum(not s.on_device for s in self.steps)
        # Logical CPU shares, so the pools fit beside each other on any cluster size, with half the
        # CPUs left unclaimed: with every CPU claimed by the pools, Ray Data's resource manager held
        # the readers back for a minute at a time on a 2-CPU machine (measured).
        share = max(0.01, cpus / (2 * (cpu_steps * workers + teachers)))
        gpus = self.num_gpus_per_worker or None
        ds = ray.data.from_items([r.to_arrays() for r in todo], override_num_blocks=len(todo))
        for step in self.steps:
            if step.on_device:
                shards_per_call = self._shards_per_call(ray, step, share, gpus)
                ds = ds.map_batches(
                    StepActor,
                    fn_constructor_args=(step,),
                    batch_size=shards_per_call,
                    compute=ray.data.ActorPoolStrategy(size=teachers),
                    num_cpus=share,
                    num_gpus=gpus,
                )
            else:
                ds = ds.map_batches(
                    StepActor, fn_constructor_args=(step,), batch_size=1, compute=ray.data.ActorPoolStrategy(size=workers), num_cpus=share
                )
        with Tally(todo, f"build (ray, {workers} workers)", self.progress) as tally:
            for row in ds.iter_rows():
                tally.done(ShardRecord.from_arrays(row))
        return tally

    def _shards_per_call(self, ray, step: Step, share: float, gpus: float | None) -> int:
        """Whole shards per teacher call: its rows per call, asked once where the teacher runs."""
        rows = ray.get(ray.remote(_rows_per_call).options(num_cpus=share, num_gpus=gpus).remote(step))
        return max(1, rows // self.config.shard_size)


def _rows_per_call(step: Step) -> int:
    step.open()
    batching = getattr(step, "batching", None)
    if batching is not None and batching.probed:
        print(batching.announcement, flush=True)
    return step.rows_per_call


def user_error(exc: BaseException | None) -> G3VLAError | None:
    """The G3VLAError that a Ray (Data) error wraps, if any."""
    seen = 0
    while exc is not None and seen < 10:
        if isinstance(exc, G3VLAError):
            return exc
        exc = getattr(exc, "cause", None) or exc.__cause__
        seen += 1
    return None

"""What both Ray executors share: their options, the Ray instance a run uses (a local one started
and stopped here without --address; a caller's own instance is left alone), and a shard's user
error unwrapped from Ray's wrappers."""

from __future__ import annotations

from abc import abstractmethod

from cache_schemas.errors import G3VLAError
from pipeline.build import BuildConfig
from pipeline.executors.base import PipelineExecutor
from pipeline.steps import StageTimes


class RayClusterExecutor(PipelineExecutor):
    """A PipelineExecutor whose shards run on a Ray cluster; subclasses implement `run_on_ray`."""

    name = "ray"

    def __init__(self, config: BuildConfig, workers: int | None = None, batch_size: int | None = None, progress: bool = True, repair: bool = False,
                 address: str | None = None, num_gpus_per_worker: float = 0.0):
        super().__init__(config, progress, repair)
        self.workers, self.batch_size, self.address, self.num_gpus_per_worker = workers, batch_size, address, num_gpus_per_worker

    def run(self, shards: list[int]) -> StageTimes:
        import ray

        started_here = not ray.is_initialized()
        if started_here:
            ray.init(address=self.address, include_dashboard=False, log_to_driver=False, configure_logging=False)
        try:
            return self.run_on_ray(ray, shards)
        except Exception as exc:
            # A shard's own error (bad input) is not retried: surface it as the user error it is.
            user = user_error(exc)
            if user is None:
                raise
            raise user from None
        finally:
            if started_here:
                ray.shutdown()

    @abstractmethod
    def run_on_ray(self, ray, shards: list[int]) -> StageTimes:
        """`run`, with Ray initialised."""


def user_error(exc: BaseException | None) -> G3VLAError | None:
    """The G3VLAError that a Ray (Data) error wraps, if any."""
    seen = 0
    while exc is not None and seen < 10:
        if isinstance(exc, G3VLAError):
            return exc
        exc = getattr(exc, "cause", None) or exc.__cause__
        seen += 1
    return None

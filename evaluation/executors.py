"""Who runs the trials: this process (`--clients 1`), N client processes on this machine
(`--clients N`), or Ray tasks on a cluster (`--executor ray`). Every executor runs `run_trial`
and hands each finished record to one callback in this process, which writes it: no trial is
handed out twice, and a trial whose process dies is run again (up to MAX_ATTEMPTS)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from evaluation.protocol import EvaluationError, TrialSpec
from evaluation.trial import EnvPool, EvalRunConfig, Outcome, run_trial, trial_record
from runtime.pool import StopRun, TaskPool
from runtime.ray_session import ray_session
from serving.client import PolicyServerError

OnResult = Callable[[dict[str, Any]], None]
MAX_ATTEMPTS = 3  # runs of a trial whose client process died, before it is recorded as failed


def _died(spec: TrialSpec, config: EvalRunConfig, why: str) -> dict[str, Any]:
    """The record of a trial whose runner died MAX_ATTEMPTS times: a failure, with the reason."""
    return trial_record(spec, config, Outcome(), why, 0.0, None, None)


def run_in_process(specs: list[TrialSpec], config: EvalRunConfig, on_result: OnResult) -> None:
    envs = EnvPool()
    try:
        for spec in specs:
            try:
                on_result(run_trial(spec, config, envs))
            except PolicyServerError as exc:
                raise EvaluationError(str(exc)) from None
    finally:
        envs.close()


class _TrialHandler:
    """A client process's trials: its env kept between trials of one task."""

    def __init__(self, config: EvalRunConfig) -> None:
        self.config, self.envs = config, EnvPool()

    def __call__(self, spec: TrialSpec) -> dict[str, Any]:
        try:
            return run_trial(spec, self.config, self.envs)
        except PolicyServerError as exc:
            raise StopRun(str(exc)) from None

    def close(self) -> None:
        self.envs.close()


def run_client_processes(specs: list[TrialSpec], config: EvalRunConfig, clients: int, on_result: OnResult) -> None:
    """N client processes (spawned: MuJoCo's GL context does not survive a fork)."""
    pool = TaskPool(
        functools.partial(_TrialHandler, config),
        clients,
        name="client",
        max_attempts=MAX_ATTEMPTS,
        affinity=lambda spec: (spec.suite, spec.task_id),
    )
    try:
        pool.run(specs, on_result, lambda spec, why: on_result(_died(spec, config, why)))
    except StopRun as exc:
        raise EvaluationError(str(exc)) from None


def run_ray(specs: list[TrialSpec], config: EvalRunConfig, on_result: OnResult, address: str | None = None) -> None:
    """One Ray task per trial (one CPU each); Ray runs a task again when its worker dies."""
    with ray_session(address) as ray:
        task = ray.remote(num_cpus=1, max_retries=MAX_ATTEMPTS - 1, retry_exceptions=False)(_ray_trial)
        refs = {task.remote(spec, config): spec for spec in specs}
        remaining = list(refs)
        while remaining:
            done, remaining = ray.wait(remaining, num_returns=1)
            for ref in done:
                try:
                    kind, payload = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    on_result(_died(refs[ref], config, f"Ray task failed {MAX_ATTEMPTS} times: {type(exc).__name__}"))
                    continue
                if kind == "server_gone":
                    for other in remaining:
                        ray.cancel(other, force=True)
                    raise EvaluationError(payload)
                on_result(payload)


_RAY_ENVS: EnvPool | None = None  # per Ray worker process: the env of the task it last ran


def _ray_trial(spec: TrialSpec, config: EvalRunConfig) -> tuple[str, Any]:
    global _RAY_ENVS
    if _RAY_ENVS is None:
        _RAY_ENVS = EnvPool()
    try:
        return "result", run_trial(spec, config, _RAY_ENVS)
    except PolicyServerError as exc:
        return "server_gone", str(exc)

"""Who runs the trials: this process (`--clients 1`), N client processes on this machine
(`--clients N`), or Ray tasks on a cluster (`--executor ray`). Every executor runs `run_trial`
and hands each finished record to one callback in this process, which writes it: no trial is
handed out twice, and a trial whose process dies is run again (up to MAX_ATTEMPTS)."""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection, wait
from typing import Any

from evaluation.protocol import EvaluationError, TrialSpec
from evaluation.trial import EnvPool, Outcome, RunConfig, run_trial, trial_record
from serving.client import PolicyServerError

OnResult = Callable[[dict[str, Any]], None]
MAX_ATTEMPTS = 3  # runs of a trial whose client process died, before it is recorded as failed


def _died(spec: TrialSpec, config: RunConfig, why: str) -> dict[str, Any]:
    """The record of a trial whose runner died MAX_ATTEMPTS times: a failure, with the reason."""
    return trial_record(spec, config, Outcome(), why, 0.0, None, None)


def run_in_process(specs: list[TrialSpec], config: RunConfig, on_result: OnResult) -> None:
    envs = EnvPool()
    try:
        for spec in specs:
            try:
                on_result(run_trial(spec, config, envs))
            except PolicyServerError as exc:
                raise EvaluationError(str(exc)) from None
    finally:
        envs.close()


def _exit_with_parent(parent: int) -> None:
    """A client whose parent was killed stops at once rather than finishing a trial nobody records."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def _client_main(conn: Connection, config: RunConfig, parent: int) -> None:
    """A client process: run the trials the parent sends until it sends None or goes away."""
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()
    envs = EnvPool()
    try:
        while True:
            try:
                spec = conn.recv()
            except EOFError:
                return
            if spec is None:
                return
            try:
                conn.send(("result", run_trial(spec, config, envs)))
            except PolicyServerError as exc:
                conn.send(("server_gone", str(exc)))
                return
    except (BrokenPipeError, KeyboardInterrupt):
        return
    finally:
        envs.close()


class _Client:
    def __init__(self, ctx: Any, config: RunConfig) -> None:
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_client_main, args=(child, config, os.getpid()), daemon=True)
        self.process.start()
        child.close()
        self.spec: TrialSpec | None = None
        self.task: tuple[str, int] | None = None

    def give(self, spec: TrialSpec) -> None:
        self.spec, self.task = spec, (spec.suite, spec.task_id)
        self.conn.send(spec)

    def stop(self) -> None:
        if self.process.is_alive():
            self.process.terminate()
        self.process.join(timeout=10)


def _reply(client: _Client) -> tuple[str, Any] | None:
    """The client's message, or None when its pipe was closed by its death."""
    try:
        return client.conn.recv()
    except (EOFError, OSError):
        return None


def _next_for(client: _Client, queue: list[TrialSpec]) -> TrialSpec:
    """The next trial of the client's current task if any (its env is built), else the first."""
    for i, spec in enumerate(queue):
        if (spec.suite, spec.task_id) == client.task:
            return queue.pop(i)
    return queue.pop(0)


def run_client_processes(specs: list[TrialSpec], config: RunConfig, clients: int, on_result: OnResult) -> None:
    """N client processes (spawned: MuJoCo's GL context does not survive a fork)."""
    ctx = mp.get_context("spawn")
    queue = list(specs)
    attempts: dict[tuple, int] = {}
    pool = [_Client(ctx, config) for _ in range(min(clients, len(queue)))]
    try:
        for client in pool:
            client.give(_next_for(client, queue))
        while any(c.spec is not None for c in pool):
            busy = [c for c in pool if c.spec is not None]
            ready = wait([c.conn for c in busy] + [c.process.sentinel for c in busy])
            for client in busy:
                reply = _reply(client) if client.conn in ready else None
                if reply is not None:
                    kind, payload = reply
                    if kind == "server_gone":
                        raise EvaluationError(payload)
                    on_result(payload)
                    client.spec = None
                elif client.conn in ready or client.process.sentinel in ready:  # died without a reply: run its trial again
                    spec = client.spec
                    attempts[spec.key] = attempts.get(spec.key, 0) + 1
                    client.stop()
                    why = f"client process died (exit code {client.process.exitcode})"
                    pool[pool.index(client)] = client = _Client(ctx, config)
                    if attempts[spec.key] >= MAX_ATTEMPTS:
                        on_result(_died(spec, config, f"{why}, {MAX_ATTEMPTS} times"))
                    else:
                        queue.insert(0, spec)
                if client.spec is None and queue:
                    client.give(_next_for(client, queue))
        for client in pool:
            client.conn.send(None)
    finally:
        for client in pool:
            client.stop()


def run_ray(specs: list[TrialSpec], config: RunConfig, on_result: OnResult, address: str | None = None) -> None:
    """One Ray task per trial (one CPU each); Ray runs a task again when its worker dies."""
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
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
    finally:
        if started_here:
            ray.shutdown()


_RAY_ENVS: EnvPool | None = None  # per Ray worker process: the env of the task it last ran


def _ray_trial(spec: TrialSpec, config: RunConfig) -> tuple[str, Any]:
    global _RAY_ENVS
    if _RAY_ENVS is None:
        _RAY_ENVS = EnvPool()
    try:
        return "result", run_trial(spec, config, _RAY_ENVS)
    except PolicyServerError as exc:
        return "server_gone", str(exc)

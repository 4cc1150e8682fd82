"""A supervised pool of task workers: N child processes, each running a handler on the tasks it is
handed, one at a time. A worker that dies has its task handed out again (up to `max_attempts`
runs, then `on_lost`), and a new worker takes its place; a handler that must stop the whole run
raises `StopRun`, which the pool raises again here. Only for tasks that are safe to run again: a
task's result is recorded by the caller's `on_result`, in this process, once."""

from __future__ import annotations

import multiprocessing as mp
import sys
from collections.abc import Callable, Hashable
from multiprocessing.connection import Connection, wait
from typing import Any, Protocol

from runtime.children import how_it_ended, start_child, stop_children


class StopRun(Exception):
    """Raised by a handler when the whole run must stop (its message is the reason)."""


class Handler(Protocol):
    def __call__(self, task: Any) -> Any: ...

    def close(self) -> None: ...


def _worker_main(conn: Connection, make_handler: Callable[[], Handler]) -> None:
    """A worker: run the tasks the parent sends until it sends None or goes away."""
    handler = make_handler()
    try:
        while True:
            try:
                task = conn.recv()
            except EOFError:
                return
            if task is None:
                return
            try:
                conn.send(("result", handler(task)))
            except StopRun as exc:
                conn.send(("stop", str(exc)))
                return
    except (BrokenPipeError, KeyboardInterrupt):
        return
    finally:
        handler.close()


class _Worker:
    def __init__(self, ctx: Any, name: str, make_handler: Callable[[], Handler]) -> None:
        self.conn, child = ctx.Pipe()
        self.process = start_child(ctx, name, _worker_main, child, make_handler)
        child.close()
        self.task: int | None = None  # the place of its task in the run's task list
        self.affinity: Hashable = None

    def give(self, i: int, task: Any, affinity: Hashable) -> None:
        self.task, self.affinity = i, affinity
        self.conn.send(task)

    def reply(self) -> tuple[str, Any] | None:
        """The worker's message, or None when its pipe was closed by its death."""
        try:
            return self.conn.recv()
        except (EOFError, OSError):
            return None


class TaskPool:
    def __init__(
        self,
        make_handler: Callable[[], Handler],
        workers: int,
        *,
        name: str = "worker",
        max_attempts: int = 3,
        affinity: Callable[[Any], Hashable] = lambda task: None,
        context: str = "spawn",
    ):
        """`make_handler`: picklable, called once in each worker. `affinity`: tasks of the same key
        go to the worker that ran the last one where possible (it holds their state: an env)."""
        self.make_handler, self.workers, self.name, self.max_attempts = make_handler, workers, name, max_attempts
        self.affinity, self.ctx = affinity, mp.get_context(context)

    def run(self, tasks: list[Any], on_result: Callable[[Any], None], on_lost: Callable[[Any, str], None]) -> None:
        """Run every task; `on_result(result)` for each, or `on_lost(task, why)` for one whose worker
        died `max_attempts` times."""
        queue, attempts = list(range(len(tasks))), [0] * len(tasks)  # tasks by their place in `tasks`
        pool = [self._new_worker(k) for k in range(min(self.workers, len(queue)))]
        try:
            for worker in pool:
                self._give_next(worker, tasks, queue)
            while any(w.task is not None for w in pool):
                busy = [w for w in pool if w.task is not None]
                ready = wait([w.conn for w in busy] + [w.process.sentinel for w in busy])
                for worker in busy:
                    reply = worker.reply() if worker.conn in ready else None
                    if reply is not None:
                        kind, payload = reply
                        if kind == "stop":
                            raise StopRun(payload)
                        on_result(payload)
                        worker.task = None
                    elif worker.conn in ready or worker.process.sentinel in ready:  # died without a reply
                        i, k = worker.task, pool.index(worker)
                        worker.process.join(timeout=10)
                        code = worker.process.exitcode
                        ended = how_it_ended(code) if code is not None else "closed its pipe"
                        attempts[i] += 1
                        lost = attempts[i] >= self.max_attempts
                        then = f"its task is given up after {self.max_attempts} runs" if lost else "its task is run again"
                        print(f"{worker.process.name} (pid {worker.process.pid}) {ended}; {then}", file=sys.stderr, flush=True)
                        stop_children([worker.process])
                        pool[k] = worker = self._new_worker(k)
                        if lost:
                            on_lost(tasks[i], f"{self.name} process {ended}, {self.max_attempts} times")
                        else:
                            queue.insert(0, i)
                    if worker.task is None and queue:
                        self._give_next(worker, tasks, queue)
            for worker in pool:
                worker.conn.send(None)
        finally:
            stop_children([w.process for w in pool])

    def _new_worker(self, k: int) -> _Worker:
        return _Worker(self.ctx, f"{self.name}-{k}", self.make_handler)

    def _give_next(self, worker: _Worker, tasks: list[Any], queue: list[int]) -> None:
        """The next task of the worker's last key if any (its state is built), else the first."""
        at = next((n for n, i in enumerate(queue) if worker.affinity is not None and self.affinity(tasks[i]) == worker.affinity), 0)
        i = queue.pop(at)
        worker.give(i, tasks[i], self.affinity(tasks[i]))

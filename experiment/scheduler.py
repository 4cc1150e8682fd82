"""Runs a plan's steps, each once: a done step is skipped, an unfinished one resumed, a new one
started; one line on stderr when a step starts and when it ends, with its time. With a records
folder (`run --publish`), each evaluation's end also publishes the folder's finished records.

In sequence, steps run in the plan's order. Side by side (`--parallel`, a machine with at least
PARALLEL_MIN_CORES cores, or Ray), a step starts as soon as the steps it reads are done and its lane
is free: one data step at a time, one evaluation (its server and clients take this machine's
cores), and one training run here or, under Ray, as many as the cluster places; so one variant's
evaluation runs while the next variant trains. Steps run in daemon threads: an interrupt or an
error ends the command at once, and each step's own resume picks up what was cut off.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from experiment import data_steps, evaluating, training
from experiment.context import Context
from experiment.publish import publish
from experiment.steps import ExperimentStep, claim, is_done, mark_done

ACTIONS: dict[str, Callable[[ExperimentStep, Context], None]] = {
    "record": data_steps.record,
    "cache": data_steps.cache,
    "align": data_steps.align,
    "train": training.train_step,
    "eval": evaluating.eval_step,
}
# Below this, a training run and an evaluation side by side slow each other down more than they gain.
PARALLEL_MIN_CORES = 8


def side_by_side(asked: bool, executor: str) -> bool:
    return asked or executor == "ray" or (os.cpu_count() or 1) >= PARALLEL_MIN_CORES


def run_plan(ctx: Context, parallel: bool) -> None:
    steps = list(ctx.plan.steps.values())
    if not parallel:
        for step in steps:
            run_step(step, ctx)
        return
    capacity = {"data": 1, "eval": 1, "train": len(steps) if ctx.executor == "ray" else 1}
    _run_side_by_side(steps, ctx, capacity)


def run_step(step: ExperimentStep, ctx: Context) -> None:
    _run_or_skip(step, ctx)
    # Also after a skipped evaluation: a run cut off between an evaluation's end and its publishing
    # publishes it when resumed.
    if step.kind == "eval" and ctx.records is not None:
        publish_finished(ctx.out, ctx.records)


def _run_or_skip(step: ExperimentStep, ctx: Context) -> None:
    folder = ctx.folder(step.key)
    if is_done(folder):
        say(f"skip  {step.title} (done in {folder.name})")
        return
    resumed = claim(folder, step)
    say(f"start {step.title}{' (resuming)' if resumed else ''} in {folder.name}")
    t0 = time.perf_counter()
    try:
        ACTIONS[step.kind](step, ctx)
    except BaseException as exc:
        say(
            f"stop  {step.title} after {seconds(time.perf_counter() - t0)} "
            f"({'interrupted' if isinstance(exc, KeyboardInterrupt) else 'failed'})"
        )
        raise
    wall = time.perf_counter() - t0
    mark_done(folder, step, wall, resumed)
    say(f"done  {step.title} in {seconds(wall)}")


def publish_finished(out: Path, records: Path) -> None:
    """The folder's finished records into the committed records folder as soon as an evaluation ends,
    so that a checkout which loses runs/ later keeps them (experiment/publish.py)."""
    if written := publish(out, records):
        say(f"publish {', '.join(f.name for f in written)} into {written[0].parent}")


def _run_side_by_side(steps: list[ExperimentStep], ctx: Context, capacity: dict[str, int]) -> None:
    ended: queue.Queue[tuple[ExperimentStep, BaseException | None]] = queue.Queue()
    pending, finished, busy = list(steps), set(), Counter()

    def work(step: ExperimentStep) -> None:
        try:
            run_step(step, ctx)
            ended.put((step, None))
        except BaseException as exc:  # handed to the main thread, which raises it
            ended.put((step, exc))

    while pending or sum(busy.values()):
        for step in list(pending):
            if set(step.deps) <= finished and busy[step.lane] < capacity[step.lane]:
                pending.remove(step)
                busy[step.lane] += 1
                threading.Thread(target=work, args=(step,), name=f"step-{step.folder_name}", daemon=True).start()
        step, error = ended.get()
        busy[step.lane] -= 1
        if error is not None:
            raise error
        finished.add(step.key)


def seconds(s: float) -> str:
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min"


def say(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)

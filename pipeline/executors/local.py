"""Local executor: the build's steps in processes (no GIL between them), streaming over bounded queues.

    N CPU workers     each claims a shard, reads + decodes + converts it and hands its frames to the
                      teacher; when the targets of one of its shards come back, it encodes,
                      compresses and writes that shard and marks it done. A worker holds at most
                      MAX_IN_FLIGHT shards, so it reads ahead while the teacher works, never further.
    1 teacher process batches the frames of every worker's shards into the batch size of its
                      device (given, or probed: pipeline/executors/teacher_batch.py) and returns each
                      shard's targets to the worker that read it.

The teacher's input queue holds at most one shard per worker, so memory is a few shards per worker
whatever the dataset's size, and a teacher that stalls stalls the readers. The parent watches every
process: one that dies (killed, out of memory) ends the build with one clear error, never a hang;
the shards it had not marked done are redone by the rerun. Children kill themselves when the parent
dies, so a killed build leaves no writer behind.
"""

from __future__ import annotations

import ctypes
import dataclasses
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from cache_schemas.errors import G3VLAError
from cache_schemas.format import open_cache
from pipeline.build import BuildConfig
from pipeline.executors.base import PipelineExecutor, one_core_per_process, shard_rows
from pipeline.executors.slots import SlotLayout, Slots
from pipeline.executors.teacher_batch import TeacherBatching, choose_batch_size
from pipeline.steps import ReadStep, ShardFrames, StageTimes, TeacherStep, WriteStep, concat_batches, slice_batch
from teacher.base import Teacher, TeacherBatch

MAX_IN_FLIGHT = 2  # shards per worker between its read and its write: one at the teacher, one read ahead
POLL_S = 0.2  # how often the parent looks at its children while it waits


class StageProcessError(G3VLAError):
    """A stage process died or failed; the shards it had not marked done are left for a rerun."""


@dataclass
class _Channels:
    """The queues between the stages (all bounded by the flow: see the module docstring)."""

    tasks: mp.Queue  # (shard, with_depth), then one None per worker
    to_teacher: mp.Queue  # ("frames", worker, shard, _SlotFrames) | ("finished", worker)
    results: list[mp.Queue]  # per worker: (shard, teacher seconds); the targets are in its slot
    events: mp.Queue  # to the parent
    layout: SlotLayout
    slot_names: list[str]  # MAX_IN_FLIGHT per worker: worker w owns slots w * MAX_IN_FLIGHT + k

    def slots(self) -> Slots:
        return Slots.attach(self.layout, self.slot_names)


@dataclass(frozen=True)
class _SlotFrames:
    """A shard's teacher input: frames and depth in a slot, the small arrays here."""

    slot: int
    rows: int
    K: np.ndarray
    valid: np.ndarray
    has_depth: bool

    def batch(self, slots: Slots) -> TeacherBatch:
        depth = slots.array(self.slot, "depth", self.rows) if self.has_depth else None
        return TeacherBatch(rgb=slots.array(self.slot, "rgb", self.rows), K=self.K, depth=depth, valid=self.valid)


@dataclass
class TeacherStats:
    """How the teacher process spent the build (after its start-up)."""

    busy_s: float = 0.0  # in the teacher's predict
    wait_s: float = 0.0  # with nothing to run, waiting for frames

    @property
    def wait_fraction(self) -> float:
        total = self.busy_s + self.wait_s
        return self.wait_s / total if total else 0.0


class LocalExecutor(PipelineExecutor):
    name = "local"

    def __init__(
        self,
        config: BuildConfig,
        workers: int | None = None,
        batch_size: int | None = None,
        progress: bool = True,
        teacher_factory: Callable[[BuildConfig], Teacher] = BuildConfig.make_teacher,
        repair: bool = False,
    ):
        """`batch_size`: view-frames per teacher call (None: probed on a GPU, a default on the CPU).
        `teacher_factory` builds the teacher in its process (benchmarks pass a stand-in)."""
        super().__init__(config, progress, repair)
        self.workers = workers or max(1, (os.cpu_count() or 2))
        self.batch_size = batch_size
        self.teacher_factory = teacher_factory
        self.teacher_stats: TeacherStats | None = None
        self.peak_in_flight = 0  # the most shards read and not yet written at one time

    def run(self, shards: list[int]) -> StageTimes:
        ctx = mp.get_context("forkserver")
        # The server imports these once; every stage process is forked from it, already warm.
        ctx.set_forkserver_preload(["pipeline.executors.local", "lerobot.datasets", "torch"])
        workers = min(self.workers, len(shards))
        slots = Slots.create(SlotLayout(self.config.shard_size, len(self.config.profile.cameras)), workers * MAX_IN_FLIGHT)
        ch = _Channels(ctx.Queue(), ctx.Queue(maxsize=workers), [ctx.Queue() for _ in range(workers)], ctx.Queue(), slots.layout, slots.names)
        procs = {"teacher": ctx.Process(target=_teacher_main, args=(self.config, self.teacher_factory, self.batch_size, workers, ch), name="teacher", daemon=True)}
        for w in range(workers):
            procs[f"worker-{w}"] = ctx.Process(target=_worker_main, args=(self.config, w, ch), name=f"worker-{w}", daemon=True)
        for p in procs.values():
            p.start()
        bar = tqdm(total=shard_rows(self.cache, shards), unit="frame", desc=f"build (local, {workers} workers)", disable=not self.progress)
        try:
            times = self._supervise(shards, workers, procs, ch, bar)
            for p in procs.values():
                p.join(timeout=60)  # each has sent its last event and is exiting by itself
            return times
        finally:
            bar.close()
            _stop(procs, ch)
            slots.close()

    def _supervise(self, shards: list[int], workers: int, procs: dict[str, mp.Process], ch: _Channels, bar: tqdm) -> StageTimes:
        times, left = StageTimes(), set(shards)
        in_flight = 0  # shards read and not yet written
        t0 = time.perf_counter()
        while left or self.teacher_stats is None:
            # Checked on every event, not only when none comes: the other stage processes keep the
            # events flowing, and a build that notices a dead worker only at its end has run on for nothing.
            _check_alive(procs, ch.events)
            try:
                event = ch.events.get(timeout=POLL_S)
            except queue.Empty:
                continue
            kind = event[0]
            if kind == "teacher_ready":
                _, needs_depth, batch, startup_s = event
                if batch.probed:
                    self.log(f"{batch.announcement}; teacher start-up {startup_s:.1f} s")
                times.extra["startup_s"] = time.perf_counter() - t0
                for shard in shards:
                    ch.tasks.put((shard, needs_depth))
                for _ in range(workers):
                    ch.tasks.put(None)
            elif kind == "read":
                times.extra.setdefault("first_read_s", time.perf_counter() - t0)
                in_flight += 1
                self.peak_in_flight = max(self.peak_in_flight, in_flight)
            elif kind == "done":
                _, shard, shard_times = event
                in_flight -= 1
                left.discard(shard)
                times.add(shard_times)
                bar.update(shard_times.frames)
            elif kind == "teacher_stats":
                self.teacher_stats = event[1]
            elif kind == "error":
                raise event[2]
        times.extra["teacher_wait_fraction"] = self.teacher_stats.wait_fraction
        return times


def _check_alive(procs: dict[str, mp.Process], events: mp.Queue) -> None:
    for name, p in procs.items():
        if p.exitcode is not None and p.exitcode != 0:
            _raise_reported_error(events)
            how = f"was killed by {signal.Signals(-p.exitcode).name}" if p.exitcode < 0 else f"exited with status {p.exitcode}"
            raise StageProcessError(f"build stage process {name} (pid {p.pid}) {how}; shards it had not marked done are left undone, rerun the build to resume")


def _raise_reported_error(events: mp.Queue) -> None:
    """A stage process that failed by itself sent its error before exiting: raise that one, not
    the bare exit status."""
    while True:
        try:
            event = events.get(timeout=POLL_S)
        except queue.Empty:
            return
        if event[0] == "error":
            raise event[2]


def _stop(procs: dict[str, mp.Process], ch: _Channels) -> None:
    for q in (ch.tasks, ch.to_teacher, ch.events, *ch.results):
        q.cancel_join_thread()  # never block the parent's exit on a queue no one reads any more
    for p in procs.values():
        if p.is_alive():
            p.kill()
    for p in procs.values():
        p.join(timeout=10)


# ---- stage processes -------------------------------------------------------------------------


def _worker_main(config: BuildConfig, worker: int, ch: _Channels) -> None:
    _run_stage(_worker, ch, config, worker, ch)


def _teacher_main(config: BuildConfig, factory: Callable[[BuildConfig], Teacher], batch_size: int | None, workers: int, ch: _Channels) -> None:
    _run_stage(_teacher, ch, config, factory, batch_size, workers, ch)


def _run_stage(main: Callable[..., None], ch: _Channels, *args) -> None:
    """Every stage process: named, dies with the parent, reports a failure to it as an event."""
    _name_process(f"g3vla-{mp.current_process().name}")
    _die_with_parent()
    # Locks that libraries create in here (tqdm's) would be registered with the parent's resource
    # tracker under forkserver, and reported leaked when this process is killed: create them as a
    # forked process does, unlinked at once (this process starts no processes of its own).
    mp.set_start_method("fork", force=True)
    try:
        main(*args)
    except BaseException as exc:  # noqa: BLE001 -- every failure goes to the parent, as one error
        ch.events.put(("error", mp.current_process().name, _portable(exc)))
        ch.events.close()
        ch.events.join_thread()
        os._exit(1)


def _name_process(name: str) -> None:
    """The name `ps`, `top` and /proc/PID/comm show (Linux; 15 characters)."""
    try:
        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME
    except (OSError, AttributeError):
        pass


def _die_with_parent() -> None:
    """A stage process outliving a killed build would write beside the rerun: watch the parent."""
    parent = mp.parent_process()

    def watch() -> None:
        parent.join()
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def _portable(exc: BaseException) -> BaseException:
    """The exception as the parent should raise it: a user error as it is, anything else with its
    traceback (it is a bug)."""
    if isinstance(exc, G3VLAError):
        return type(exc)(*exc.args)
    return RuntimeError(f"build stage process {mp.current_process().name} failed:\n{''.join(traceback.format_exception(exc))}")


def _worker(config: BuildConfig, worker: int, ch: _Channels) -> None:
    one_core_per_process()
    cache = open_cache(config.out, mode="r+", require_complete=False)
    read, write, slots = ReadStep(config, cache), WriteStep(config, cache), ch.slots()
    free = [worker * MAX_IN_FLIGHT + k for k in range(MAX_IN_FLIGHT)]
    pending: dict[int, tuple[ShardFrames, int]] = {}
    more = True

    def finish(result: tuple[int, float]) -> None:
        shard, teacher_s = result
        item, slot = pending.pop(shard)
        item.times.teacher += teacher_s
        ch.events.put(("done", shard, write(item, slots.array(slot, "targets", item.num_rows))))
        free.append(slot)

    while more or pending:
        if not free or (pending and not more):
            finish(ch.results[worker].get())
            continue
        try:
            finish(ch.results[worker].get_nowait())
            continue
        except queue.Empty:
            pass
        task = ch.tasks.get()
        if task is None:
            more = False
            ch.to_teacher.put(("finished", worker))
            continue
        shard, with_depth = task
        item, slot = read(shard, with_depth), free.pop()
        pending[shard] = (item, slot)
        ch.events.put(("read", shard))
        ch.to_teacher.put(("frames", worker, shard, _to_slot(item, slots, slot)))  # blocks while the teacher is behind


def _to_slot(item: ShardFrames, slots: Slots, slot: int) -> _SlotFrames:
    f, n = item.frames, item.num_rows
    slots.array(slot, "rgb", n)[...] = f.rgb
    if f.depth is not None:
        slots.array(slot, "depth", n)[...] = f.depth
    return _SlotFrames(slot, n, f.K, f.valid, f.depth is not None)


@dataclass
class _Queued:
    """A shard's frames at the teacher, some of its rows already run."""

    worker: int
    shard: int
    slot: int
    frames: TeacherBatch
    done_rows: int = 0
    seconds: float = 0.0

    @property
    def rows_left(self) -> int:
        return int(self.frames.valid.shape[0]) - self.done_rows


def _teacher(config: BuildConfig, factory: Callable[[BuildConfig], Teacher], batch_size: int | None, workers: int, ch: _Channels) -> None:
    t0 = time.perf_counter()
    # The teacher keeps torch's default thread count, though beside busy workers a narrower pool
    # ran pi3x tiny 3x faster here: pi3x's float32 targets on the CPU change in the last bit with
    # the thread count (measured), and a cache must not depend on how many workers built it.
    batching: TeacherBatching = choose_batch_size(config, batch_size, factory)
    step, slots = TeacherStep(batching.teacher), ch.slots()
    ch.events.put(("teacher_ready", batching.teacher.needs_depth, _without_teacher(batching), time.perf_counter() - t0))
    stats = TeacherStats()
    views = len(config.profile.cameras)
    buffer: list[_Queued] = []
    finished = 0
    started = False
    while finished < workers or buffer:
        rows_wanted = max(1, batching.size // views)
        while sum(q.rows_left for q in buffer) < rows_wanted and finished < workers:
            t_wait = time.perf_counter()
            try:
                message = ch.to_teacher.get(block=not buffer)  # with frames in hand, take only what is there
            except queue.Empty:
                break
            if started and not buffer:
                stats.wait_s += time.perf_counter() - t_wait
            if message[0] == "finished":
                finished += 1
                continue
            started = True
            _, worker, shard, frames = message
            buffer.append(_Queued(worker, shard, frames.slot, frames.batch(slots)))
        if not buffer:
            continue
        stats.busy_s += _run_batch(step, batching, buffer, rows_wanted, ch, slots, stats)
    ch.events.put(("teacher_stats", stats))


def _run_batch(step: TeacherStep, batching: TeacherBatching, buffer: list[_Queued], rows_wanted: int, ch: _Channels, slots: Slots, stats: TeacherStats) -> float:
    """Run the teacher on the next `rows_wanted` rows of the buffer (across shards), the targets
    into each shard's slot; send back the shards that are complete. Returns the teacher's seconds."""
    parts, taken = [], []
    need = rows_wanted
    for q in buffer:
        if need == 0:
            break
        k = min(need, q.rows_left)
        parts.append(slice_batch(q.frames, q.done_rows, q.done_rows + k))
        taken.append((q, k))
        need -= k
    batch = concat_batches(parts)
    t0 = time.perf_counter()
    targets = batching.predict(step, batch)
    seconds = time.perf_counter() - t0
    rows = int(batch.valid.shape[0])
    at = 0
    for q, k in taken:
        slots.array(q.slot, "targets", q.done_rows + k)[q.done_rows :] = targets[at : at + k]
        q.done_rows += k
        q.seconds += seconds * k / rows
        at += k
    while buffer and buffer[0].rows_left == 0:
        q = buffer.pop(0)
        ch.results[q.worker].put((q.shard, q.seconds))
    return seconds



def _without_teacher(batching: TeacherBatching) -> TeacherBatching:
    """The batching as the parent is told of it (the teacher itself stays in its process)."""
    return dataclasses.replace(batching, teacher=None)

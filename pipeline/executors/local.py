"""Local executor: the build's steps in processes (no GIL between them), streaming over bounded queues.

    N CPU workers     each claims a shard, runs the read step on it and hands its record to the
                      teacher; when the targets of one of its shards come back, it runs the write
                      step on that shard. A worker holds at most MAX_IN_FLIGHT shards, so it reads
                      ahead while the teacher works, never further.
    1 teacher process runs the teacher step on runs of rows cut across every worker's shards, in
                      the step's rows per call, and returns each shard to the worker that read it.

Records cross processes through shared-memory slots (pipeline/executors/slots.py, the record's
codec): only small arrays go through the queues. The teacher's input queue holds at most one shard
per worker, so memory is a few shards per worker whatever the dataset's size, and a teacher that
stalls stalls the readers. The stage processes are a runtime.process_group.ProcessGroup under
forkserver: one that dies (killed, out of memory) ends the build with one clear error, never a
hang; the shards it had not marked done are redone by the rerun. Children kill themselves when the
parent dies, so a killed build leaves no writer behind.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import shutil
import time
from dataclasses import dataclass

from cache_schemas.errors import CacheError, G3VLAError
from cache_schemas.format import num_shards
from pipeline.build import BuildConfig
from pipeline.executors.base import PipelineExecutor, Tally
from pipeline.executors.slots import SHARED_MEMORY, SlotLayout, Slots, named_semaphores, slot_prefix
from pipeline.record import ShardRecord
from pipeline.steps import ReadStep, Step, TeacherStep, WriteStep
from runtime.children import ChildDied
from runtime.process_group import ProcessGroup
from runtime.threads import one_core_per_process

MAX_IN_FLIGHT = 2  # shards per worker between its read and its write: one at the teacher, one read ahead
POLL_S = 0.2  # how often the parent looks at its children while it waits
# The fork server imports these once; every stage process is forked from it, already warm.
PRELOAD = ["pipeline.executors.local", "lerobot.datasets", "torch"]


class StageProcessError(G3VLAError):
    """A stage process died or failed; the shards it had not marked done are left for a rerun."""


@dataclass
class _Channels:
    """The queues between the stages (all bounded by the flow: see the module docstring)."""

    tasks: mp.Queue  # todo records' (shard, start, stop), then one None per worker
    to_teacher: mp.Queue  # ("record", worker, slot, message) | ("finished", worker)
    results: list[mp.Queue]  # per worker: (slot, teacher seconds); the targets are in its slot
    events: mp.Queue  # to the parent (the group's)
    layout: SlotLayout
    slot_names: list[str]  # MAX_IN_FLIGHT per worker: worker w owns slots w * MAX_IN_FLIGHT + k

    def slots(self) -> Slots:
        return Slots.attach(self.layout, self.slot_names)


class LocalExecutor(PipelineExecutor):
    name = "local"

    def __init__(self, config: BuildConfig, workers: int | None = None, **options):
        super().__init__(config, **options)
        self.workers = workers or max(1, (os.cpu_count() or 2))

    def check_resources(self, num_frames: int) -> None:
        """The shards in flight live in /dev/shm: refuse a shard size whose slots would not fit, before
        a cache of that shard size exists (a rerun with a smaller one would be another build)."""
        super().check_resources(num_frames)
        workers = min(self.workers, num_shards(num_frames, self.config.shard_size))
        layout = SlotLayout(self.config.shard_size, self.config.num_views)
        need, free = workers * MAX_IN_FLIGHT * layout.nbytes, shutil.disk_usage(SHARED_MEMORY).free
        if need > free:
            raise CacheError(
                f"--shard-size {self.config.shard_size} needs {need / 2**30:.1f} GiB of shared memory for {workers} worker(s) x "
                f"{MAX_IN_FLIGHT} shards in flight, and {SHARED_MEMORY} has {free / 2**30:.1f} GiB free; "
                "use a smaller --shard-size or fewer --workers"
            )

    def run(self, todo: list[ShardRecord]) -> Tally:
        read, teacher, write = self.steps
        workers = min(self.workers, len(todo))
        prefix = slot_prefix(self.config.out)
        slots = Slots.create(SlotLayout(self.config.shard_size, self.config.num_views), workers * MAX_IN_FLIGHT, prefix)
        with named_semaphores(prefix):
            group = ProcessGroup("build stage process", start_method="forkserver", preload=PRELOAD, user_errors=(G3VLAError,))
            ch = _Channels(
                group.queue(),
                group.queue(maxsize=workers),
                [group.queue() for _ in range(workers)],
                group.events,
                slots.layout,
                slots.names,
            )
        try:
            with group:
                group.start("teacher", _teacher, ch, teacher, workers)
                for w in range(workers):
                    group.start(f"worker-{w}", _worker, ch, read, write, w)
                for record in todo:
                    ch.tasks.put((record.shard, record.start, record.stop))
                for _ in range(workers):
                    ch.tasks.put(None)
                with Tally(todo, f"build (local, {workers} workers)", self.progress) as tally:
                    self._supervise({r.shard for r in todo}, group, tally)
                group.join(timeout_s=60)  # each has sent its last event and is exiting by itself
            return tally
        finally:
            slots.close()

    def _supervise(self, left: set[int], group: ProcessGroup, tally: Tally) -> None:
        teacher_done = False
        while left or not teacher_done:
            try:
                event = group.next_event(POLL_S)
            except ChildDied as exc:
                raise StageProcessError(f"{exc}; shards it had not marked done are left undone, rerun the build to resume") from None
            if event is None:
                continue
            kind = event[0]
            if kind == "teacher_ready" and event[1]:
                self.log(event[1])
            elif kind == "read":
                tally.read()
            elif kind == "done":
                done = ShardRecord.from_arrays(event[1])
                left.discard(done.shard)
                tally.done(done)
            elif kind == "teacher_done":
                teacher_done = True


# ---- stage processes -------------------------------------------------------------------------


def _worker(ch: _Channels, read: ReadStep, write: WriteStep, worker: int) -> None:
    one_core_per_process()
    read.open()
    write.open()
    slots = ch.slots()
    free = [worker * MAX_IN_FLIGHT + k for k in range(MAX_IN_FLIGHT)]
    pending: dict[int, ShardRecord] = {}  # by slot: shards read and not yet written
    more = True

    def finish(result: tuple[int, float]) -> None:
        slot, teacher_s = result
        record = pending.pop(slot)
        record.targets, record.depth = slots.array(slot, "targets", record.num_rows), None
        record.times.teacher += teacher_s
        [done] = write([record])
        ch.events.put(("done", done.to_arrays()))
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
        [record], slot = read([ShardRecord.todo(*task)]), free.pop()
        pending[slot] = record
        ch.events.put(("read",))
        ch.to_teacher.put(("record", worker, slot, slots.put(slot, record)))  # blocks while the teacher is behind


@dataclass
class _Queued:
    """A shard's record at the teacher, some of its rows already run."""

    worker: int
    slot: int
    record: ShardRecord
    done_rows: int = 0
    seconds: float = 0.0

    @property
    def rows_left(self) -> int:
        return self.record.num_rows - self.done_rows


def _teacher(ch: _Channels, step: TeacherStep, workers: int) -> None:
    # The teacher keeps torch's default thread count, though beside busy workers a narrower pool
    # ran pi3x tiny 3x faster here: pi3x's float32 targets on the CPU change in the last bit with
    # the thread count (measured), and a cache must not depend on how many workers built it.
    t0 = time.perf_counter()
    step.open()
    announce = f"{step.batching.announcement}; teacher start-up {time.perf_counter() - t0:.1f} s" if step.batching.probed else ""
    ch.events.put(("teacher_ready", announce))
    slots, with_depth = ch.slots(), step.config.teacher.plugin.needs_depth
    buffer: list[_Queued] = []
    finished = 0
    while finished < workers or buffer:
        while sum(q.rows_left for q in buffer) < step.rows_per_call and finished < workers:
            try:
                message = ch.to_teacher.get(block=not buffer)  # with frames in hand, take only what is there
            except queue.Empty:
                break
            if message[0] == "finished":
                finished += 1
                continue
            _, worker, slot, arrays = message
            buffer.append(_Queued(worker, slot, slots.get(slot, arrays, with_depth)))
        if buffer:
            _run_call(step, buffer, ch)
    ch.events.put(("teacher_done",))


def _run_call(step: Step, buffer: list[_Queued], ch: _Channels) -> None:
    """One teacher call on the next `rows_per_call` rows of the buffer (across shards), the targets
    into each shard's slot; send back the shards that are complete."""
    runs, taken, need = [], [], step.rows_per_call
    for q in buffer:
        if need == 0:
            break
        k = min(need, q.rows_left)
        runs.append(q.record.rows(q.done_rows, q.done_rows + k))
        taken.append(q)
        need -= k
    for q, run in zip(taken, step(runs), strict=True):
        q.record.targets[q.done_rows : q.done_rows + run.num_rows] = run.targets
        q.done_rows += run.num_rows
        q.seconds += run.times.teacher
    while buffer and buffer[0].rows_left == 0:
        q = buffer.pop(0)
        ch.results[q.worker].put((q.slot, q.seconds))

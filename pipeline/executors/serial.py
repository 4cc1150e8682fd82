"""Serial executor: every step in this process, one shard at a time, through the whole list.

The executor to debug a step or a teacher with (a breakpoint or a traceback lands in the step
itself), and the tests' executor wherever the scheduling is not what is tested: it writes the same
bytes as the others (tests check it), because a shard's bytes depend only on its frames.
"""

from __future__ import annotations

from pipeline.executors.base import PipelineExecutor, Tally
from pipeline.record import ShardRecord
from pipeline.steps import run_records


class SerialExecutor(PipelineExecutor):
    name = "serial"

    def run(self, todo: list[ShardRecord]) -> Tally:
        for step in self.steps:
            step.open(self.cache)
        with Tally(todo, "build (serial)", self.progress) as tally:
            for record in todo:
                tally.done(*run_records(self.steps, [record]))
        return tally

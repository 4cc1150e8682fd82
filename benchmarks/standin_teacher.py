"""A teacher stand-in for benchmarks (and the queue-bound test), plugged in as any teacher of one's
own is (`TeacherSpec("benchmarks.standin_teacher:PLUGIN", {"rate": R})`): it accepts batches and
returns targets at a fixed rate of R view-frames per second, waiting on a timer without using the
CPU, as a GPU makes its host wait. Its targets are constant (finite) maps. `PLUGIN_WITH_DEPTH` is
the same stand-in for a build whose readers decode depth too, as sim_depth's do."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from teacher.base import TeacherBatch, TeacherInfo, TeacherOption, TeacherPlugin
from teacher.registry import TeacherSpec


class FixedRateTeacher:
    """Returns zero targets at `rate` view-frames per second, sleeping as a GPU makes its host wait."""

    def __init__(self, rate: float, stats_file: str | None = None):
        """`stats_file`: where the stand-in writes how it spent the build so far, after every call
        (JSON: seconds busy, and seconds waiting for frames between its calls)."""
        self.rate, self.stats_file = rate, stats_file
        self.info = TeacherInfo(name="fixed_rate_standin", version="1", checkpoint_sha256=None, config={"rate": rate})
        self._targets: dict[tuple[int, ...], np.ndarray] = {}
        self._busy_s, self._wait_s, self._last_return = 0.0, 0.0, None

    def predict(self, batch: TeacherBatch) -> np.ndarray:
        t0 = time.perf_counter()
        b, v, h, w = batch.rgb.shape[:4]
        time.sleep(b * v / self.rate)
        shape = (b, v, 4, h, w)
        if shape not in self._targets:
            self._targets[shape] = np.zeros(shape, np.float32)
        self._record(t0)
        return self._targets[shape]

    def _record(self, started: float) -> None:
        now = time.perf_counter()
        if self._last_return is not None:
            self._wait_s += started - self._last_return
        self._busy_s += now - started
        self._last_return = now
        if self.stats_file:
            Path(self.stats_file).write_text(json.dumps({"busy_s": self._busy_s, "wait_s": self._wait_s}))


def wait_fraction(stats_file: Path) -> float:
    """The share of the stand-in's time (after its first call) spent waiting for frames."""
    stats = json.loads(Path(stats_file).read_text())
    return stats["wait_s"] / (stats["wait_s"] + stats["busy_s"])


def _plugin(needs_depth: bool) -> TeacherPlugin:
    def make(options, target) -> FixedRateTeacher:
        return FixedRateTeacher(float(options["rate"]), options["stats_file"])

    return TeacherPlugin(
        name="fixed_rate_standin",
        description="a fixed-rate stand-in for a teacher on an accelerator (benchmarks)",
        options=(
            TeacherOption("rate", "view-frames per second", default="1e9"),
            TeacherOption("stats_file", "where to write its busy and waiting seconds", kind="path"),
        ),
        describe=lambda options, target: make(options, target).info,
        build=make,
        needs_depth=needs_depth,
    )


PLUGIN = _plugin(needs_depth=False)
PLUGIN_WITH_DEPTH = _plugin(needs_depth=True)


def standin_spec(rate: float, needs_depth: bool = False, stats_file: Path | None = None) -> TeacherSpec:
    options = {"rate": str(rate), "stats_file": None if stats_file is None else str(stats_file)}
    return TeacherSpec(f"benchmarks.standin_teacher:{'PLUGIN_WITH_DEPTH' if needs_depth else 'PLUGIN'}", options)

"""Fixed-per-task calibration: a table from a task's language instruction to a camera's K and
camera-to-world (LIBERO's agentview, which each scene sets in its own code; any fixed camera that
moves between tasks but not within one).

An instruction is matched after normalisation (case, runs of whitespace, a trailing full stop), and
against every name the table gives a task (LIBERO: the instruction of its task file name, and the
BDDL file's `:language`). An instruction the table does not hold, or one that names tasks of
different calibrations, is an error, never a guess.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from cache_schemas.camera import scale_intrinsics
from cache_schemas.errors import DatasetError

# Two tasks with calibrations closer than this are the same camera (the simulator's own rounding).
_SAME_CAMERA_ATOL = 1e-9


def normalise_instruction(text: str) -> str:
    return re.sub(r"\s+", " ", text).strip().rstrip(".").strip().lower()


@dataclass(frozen=True)
class TaskCamera:
    """One task's camera, as the table holds it: pinhole K (pixel centres at +0.5) and c2w (OpenCV axes)."""

    suite: str
    task_id: int
    instructions: tuple[str, ...]  # every name of the task (matched normalised)
    K: tuple[tuple[float, ...], ...]
    c2w: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class PerTask:
    entries: tuple[TaskCamera, ...]
    image_size: tuple[int, int]  # (height, width) that each K is for
    suites: tuple[str, ...] | None = None  # look tasks up only in these suites (None: all)
    table: str | None = None  # the table's name
    table_sha256: str | None = None

    def lookup(self, instruction: str, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """(K, c2w) of the task with this instruction, K for frames of (height, width)."""
        wanted = normalise_instruction(instruction)
        found = [
            e
            for e in self.entries
            if (self.suites is None or e.suite in self.suites) and wanted in map(normalise_instruction, e.instructions)
        ]
        where = f"calibration table '{self.table}'" + (f" (suites {', '.join(self.suites)})" if self.suites else "")
        if not found:
            raise DatasetError(f"task {instruction!r} is not in {where}; per-task calibration needs one of the table's instructions")
        distinct = _distinct_cameras(found)
        if len(distinct) > 1:
            tasks = ", ".join(f"{e.suite} task {e.task_id}" for e in found)
            raise DatasetError(
                f"task {instruction!r} is ambiguous in {where}: it names {tasks}, whose cameras differ; restrict the profile's suites"
            )
        K = scale_intrinsics(np.asarray(distinct[0].K, dtype=np.float64), width / self.image_size[1], height / self.image_size[0])
        return K, np.asarray(distinct[0].c2w, dtype=np.float64)

    def as_attrs(self) -> dict:
        """The entries lookups can reach (those of `suites`), with the table's name and hash."""
        reachable = [e for e in self.entries if self.suites is None or e.suite in self.suites]
        return {
            "table": self.table,
            "table_sha256": self.table_sha256,
            "suites": list(self.suites) if self.suites else None,
            "image_size": list(self.image_size),
            "tasks": [
                {
                    "suite": e.suite,
                    "task_id": e.task_id,
                    "instructions": list(e.instructions),
                    "K": [list(r) for r in e.K],
                    "c2w": [list(r) for r in e.c2w],
                }
                for e in reachable
            ],
        }


def _distinct_cameras(entries: list[TaskCamera]) -> list[TaskCamera]:
    distinct: list[TaskCamera] = []
    for e in entries:
        if not any(
            np.allclose(e.K, d.K, rtol=0, atol=_SAME_CAMERA_ATOL) and np.allclose(e.c2w, d.c2w, rtol=0, atol=_SAME_CAMERA_ATOL)
            for d in distinct
        ):
            distinct.append(e)
    return distinct

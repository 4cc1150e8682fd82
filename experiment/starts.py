"""Where each trial's picked object started, and how often a policy succeeded from there: the
points of the results document's placement figure (experiment/figures.py `starts_figure`).

A trial record's `objects_start` holds every movable body's start (body -> [x, y, z, yaw], world
metres). The picked object is the task's goal's (libero_sim.scripted_policy.pick_place_goal, read
from the task's BDDL file); its body there is robosuite's root body of the object, `<name>_main`.
The evaluation seed fixes trial k's placement (libero_sim.placements.trial_seed), whatever the
training seed and the camera shift, so trial k of every variant starts from the same scene: a point
is one placement, with how many of its trials (one per training seed and camera shift) succeeded.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

from cache_schemas.errors import G3VLAError


@dataclass(frozen=True)
class Start:
    """One placement of a task: where its picked object started, and how many of its trials succeeded."""

    x: float
    y: float
    successes: int
    trials: int


@functools.cache
def picked_body(suite: str, task_id: int) -> str:
    """The body of the object a pick-and-place task picks, as `objects_start` names it."""
    from libero_sim.scripted_policy import pick_place_goal

    goal = pick_place_goal(suite, task_id)
    if goal is None:
        raise G3VLAError(f"{suite} task {task_id} is not one pick-and-place: its trials have no picked object to place")
    return f"{goal.picked}_main"


def has_starts(records: list[dict[str, Any]]) -> bool:
    return bool(records) and all(r.get("objects_start") for r in records)


def starts(records: list[dict[str, Any]]) -> dict[tuple[str, int], list[Start]]:
    """Per (suite, task id), one Start per placement (trial index)."""
    grouped: dict[tuple[str, int], dict[int, list[dict[str, Any]]]] = {}
    for r in records:
        grouped.setdefault((r["suite"], r["task_id"]), {}).setdefault(r["trial"], []).append(r)
    out = {}
    for (suite, task_id), placements in sorted(grouped.items()):
        body = picked_body(suite, task_id)
        points = []
        for trials in placements.values():
            x, y = _position(trials[0], body)
            if any(_position(t, body) != (x, y) for t in trials):
                raise G3VLAError(f"{suite} task {task_id} trial {trials[0]['trial']}: its trials started from different places")
            points.append(Start(x, y, sum(bool(t["success"]) for t in trials), len(trials)))
        out[(suite, task_id)] = points
    return out


def _position(record: dict[str, Any], body: str) -> tuple[float, float]:
    if body not in record["objects_start"]:
        raise G3VLAError(f"trial {record['trial']} of {record['suite']} task {record['task_id']}: objects_start has no {body}")
    x, y = record["objects_start"][body][:2]
    return float(x), float(y)

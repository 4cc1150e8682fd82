"""What a LIBERO recording is before anything is recorded: its episodes (which task, which slot
among that task's episodes, a packaged init state or a fresh placement), the request that names it
(`Recording`, whose `as_dict` is the stored key of a recording), and the seed of each fresh
placement.

The recording's choice lists and defaults live here, once; `g3vla-cache record-libero`, the
experiment spec's `data.record` and the recorder's functions all take them from here (the
placement choices from libero_sim/placements.py).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass

from cache_schemas.errors import DatasetError
from libero_sim import simulator
from libero_sim.camera_shift import NamedShift
from libero_sim.dataset_layout import MIN_EPISODE_FRAMES
from libero_sim.episode_start import episode_schedule
from libero_sim.placements import BENCHMARK, RECORDING_DEFAULT, NamedPlacement
from libero_sim.scripted_policy import pick_place_goal
from libero_sim.seed_streams import stream

KEEP_SUCCESSFUL, KEEP_ALL = "successful", "all"
KEEP_CHOICES = (KEEP_SUCCESSFUL, KEEP_ALL)
DEFAULT_KEEP = KEEP_SUCCESSFUL
# The step limit of an episode: libero_object's evaluation limit (evaluation/protocol.py), which
# every committed experiment records with (and the scripted-success measurements ran under), and
# above libero_spatial's 220. One number, not each suite's own: a recording mixes suites and its
# request holds one limit. The scripted policy succeeds within 130 steps, so the limit only bounds
# the attempts that fail.
MAX_STEPS = 280
SIZE = 256  # rendered px, square: the evaluation protocol's render size
SEED = 0
WORKERS = 1  # recording processes; the count changes how fast, never what is recorded
SUITES = ("libero_object", "libero_spatial")  # `--episodes` cycles over their pick-and-place tasks
EPISODES = 2
REPO_ID = "g3vla/libero_sim"
MAX_ATTEMPTS = 10  # placements tried per episode under keep successful before it is given up


@dataclass(frozen=True)
class Episode:
    """One episode of a recording: its task, its place among the recording's episodes of that task
    (`slot`), and where its objects start: a packaged init state, or None for a fresh placement."""

    suite: str
    task_id: int
    slot: int
    init_index: int | None

    @property
    def name(self) -> str:
        return f"{self.suite}-task{self.task_id:02d}-ep{self.slot:04d}"


@dataclass(frozen=True)
class Recording:
    """What to record; two recordings are the same when these are (a rerun must match)."""

    episodes: tuple[Episode, ...]
    max_steps: int = MAX_STEPS
    size: int = SIZE
    seed: int = SEED
    keep: str = DEFAULT_KEEP
    repo_id: str = REPO_ID
    camera: NamedShift = NamedShift("none")  # the agentview camera's randomization, drawn per episode attempt
    # Where the objects start; the episodes' init_index already says fresh or benchmark.
    placements: NamedPlacement = NamedPlacement(RECORDING_DEFAULT)

    def as_dict(self) -> dict:
        d = json.loads(json.dumps(asdict(self)))
        if self.placements.bands is None:  # fresh or benchmark: a request as written before widened placements
            del d["placements"]
        return d


def parse_tasks(text: str) -> list[tuple[str, int]]:
    """'libero_object:0,libero_object:1' -> [(suite, task_id), ...], checked against LIBERO: the
    suite exists, the task id is in range and the task is one the scripted policy can do."""
    tasks = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        suite, sep, task = item.partition(":")
        if not sep or not task.isdigit():
            raise DatasetError(f"--tasks {item!r}: expected SUITE:ID, e.g. libero_object:0")
        tasks.append(check_task(suite, int(task)))
    if not tasks:
        raise DatasetError("--tasks names no task")
    if len(set(tasks)) != len(tasks):
        raise DatasetError(f"--tasks {text!r} names a task twice")
    return tasks


def check_task(suite: str, task_id: int) -> tuple[str, int]:
    check_suite(suite)
    n = simulator.num_tasks(suite)
    if not 0 <= task_id < n:
        raise DatasetError(f"{suite} has tasks 0-{n - 1}, not {task_id}")
    if pick_place_goal(suite, task_id) is None:
        raise DatasetError(
            f"{suite}:{task_id} ('{simulator.task_language(suite, task_id)}') is not one pick-and-place; the scripted recorder cannot do it"
        )
    return suite, task_id


def check_suite(suite: str) -> None:
    if suite not in simulator.PACKAGED_SUITES:
        raise DatasetError(f"unknown LIBERO suite '{suite}' (known: {', '.join(simulator.PACKAGED_SUITES)})")


def check_keep(keep: str, where: str) -> None:
    """`where` names the setting as the user wrote it (--keep, data.record.keep)."""
    if keep not in KEEP_CHOICES:
        raise DatasetError(f"{where} {keep!r}: expected one of {', '.join(KEEP_CHOICES)}")


def check_max_steps(max_steps: int, where: str) -> None:
    if max_steps < MIN_EPISODE_FRAMES:
        raise DatasetError(
            f"{where} {max_steps}: an episode needs at least {MIN_EPISODE_FRAMES} frames (LeRobot's depth video encoder fails on fewer)"
        )


def task_episodes(tasks: Sequence[tuple[str, int]], per_task: int, placements: str) -> list[Episode]:
    """`per_task` episodes of each task, task by task; benchmark placements take the packaged init
    states in order."""
    episodes = []
    for suite, task_id in tasks:
        n_init = len(simulator.init_states(suite, task_id)) if placements == BENCHMARK else 0
        episodes += [Episode(suite, task_id, k, k % n_init if n_init else None) for k in range(per_task)]
    return episodes


def scheduled_episodes(suites: Sequence[str], episodes: int, seed: int, placements: str) -> list[Episode]:
    """`--episodes N --suites ...`: the tasks of `episode_schedule`, each episode's slot counted per
    task; benchmark placements keep the schedule's init states."""
    out, seen = [], {}
    for spec in episode_schedule(suites, episodes, seed):
        key = (spec.suite, spec.task_id)
        slot = seen[key] = seen.get(key, -1) + 1
        out.append(Episode(spec.suite, spec.task_id, slot, spec.init_index if placements == BENCHMARK else None))
    return out


def placement_seed(seed: int, episode: Episode, attempt: int) -> int:
    """The env seed of a fresh placement: a function of the recording seed, the task, the slot and
    the attempt alone, so the episode is the same whichever worker records it."""
    return int(stream(seed, episode.suite, episode.task_id, episode.slot, attempt).generate_state(1)[0])

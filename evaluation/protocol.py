"""The evaluation protocol's constants and the list of trials (openpi `examples/libero/main.py`,
which the paper follows; docs/design.md, "Facts the code relies on")."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from cache_schemas.errors import G3VLAError
from libero_sim.placements import BENCHMARK
from libero_sim.seed_streams import stream

IMAGE_SIZE = 256  # OffScreenRenderEnv camera_heights = camera_widths
SEED = 7  # numpy and env.seed
WAIT_STEPS = 10  # no-op steps after the init state, before the policy acts (objects settle)
WAIT_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)  # still, gripper open
REPLAN_STEPS = 5  # actions executed from each chunk before asking again
TRIALS_PER_TASK = 50
# Policy steps per trial, not counting the wait (the longest demonstration of each suite, rounded up).
MAX_STEPS: dict[str, int] = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")  # the paper's four


class EvaluationError(G3VLAError):
    """The evaluation cannot go on as asked (bad arguments, results of another run, server gone)."""


@dataclass(frozen=True, order=True)
class TrialSpec:
    """One trial: init state `trial` of a task (openpi: trial k starts from init state k), or under
    other `placements` (libero_sim/placements.py) the trial's own seeded placement, with the
    agentview camera moved by the named camera shift (`none`: the protocol's fixed camera) and the
    cameras in `withhold` sent as mid-grey images (evaluation/withhold.py; (): none)."""

    suite: str
    task_id: int
    trial: int
    camera_shift: str = "none"
    withhold: tuple[str, ...] = ()
    placements: str = BENCHMARK

    @property
    def init_state(self) -> int | None:
        return self.trial if self.placements == BENCHMARK else None

    @property
    def key(self) -> tuple[str, int, int, str, tuple[str, ...], str]:
        return (self.suite, self.task_id, self.trial, self.camera_shift, self.withhold, self.placements)

    def to_dict(self) -> dict:
        return {**asdict(self), "withhold": list(self.withhold)}


def max_steps(suite: str, override: int | None = None) -> int:
    """The suite's step limit, or `override` (smoke tests only: results say which was used)."""
    if override is not None:
        return override
    if suite not in MAX_STEPS:
        raise EvaluationError(f"unknown suite {suite!r}; expected one of {', '.join(MAX_STEPS)}")
    return MAX_STEPS[suite]


def noise_seed(seed: int, suite: str, task_id: int, trial: int, request: int) -> int:
    """The policy's noise seed for request `request` (0, 1, ...) of trial `trial`, in [0, 2**63): a
    rerun of a trial asks with the same seeds, so the same policy acts the same (the server's seeded
    noise is batch-invariant, docs/serving.md). It depends on neither the camera shift nor the
    withheld cameras, so twins differ only in what they vary, and two policies meet the same noise."""
    return int(stream("noise", seed, suite, task_id, trial, request).generate_state(1, np.uint64)[0] >> np.uint64(1))


def trial_specs(
    suites: Sequence[str],
    tasks: Sequence[int] | None,
    trials_per_task: int,
    camera_shifts: Sequence[str] = ("none",),
    withhold: Sequence[tuple[str, ...]] = ((),),
    placements: str = BENCHMARK,
    withheld_trials_per_task: int | None = None,
) -> list[TrialSpec]:
    """Every trial of the run at each camera shift under each withholding, ordered by suite, task,
    shift, withholding and trial (so a client keeps its env). Benchmark placements have as many
    trials as the task has init states; drawn ones any number. A withholding runs the first
    `withheld_trials_per_task` of them (None: all), so each of its trials has its twin seen whole."""
    from libero_sim import simulator

    if withheld_trials_per_task is not None and not any(withhold):
        raise EvaluationError(f"{withheld_trials_per_task} withheld trials per task, but no camera is withheld: nothing would run them")
    withheld = trials_per_task if withheld_trials_per_task is None else withheld_trials_per_task
    if withheld > trials_per_task:
        raise EvaluationError(
            f"{withheld} withheld trials per task, of {trials_per_task}: a withheld trial is one of the trials seen whole"
        )
    specs = []
    for suite in suites:
        max_steps(suite)  # unknown suites fail before any work
        n_tasks = simulator.num_tasks(suite)
        chosen = range(n_tasks) if tasks is None else tasks
        for task_id in chosen:
            if not 0 <= task_id < n_tasks:
                raise EvaluationError(f"{suite} has tasks 0-{n_tasks - 1}; got task {task_id}")
            n_init = len(simulator.init_states(suite, task_id))
            if placements == BENCHMARK and trials_per_task > n_init:
                raise EvaluationError(f"{suite} task {task_id} has {n_init} init states; asked for {trials_per_task} trials")
            specs += [
                TrialSpec(suite, task_id, k, shift, tuple(w), placements)
                for shift in camera_shifts
                for w in withhold
                for k in range(withheld if w else trials_per_task)
            ]
    return specs

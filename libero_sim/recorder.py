"""Record scripted LIBERO demonstrations in the real simulator into a LeRobot v3 dataset, with
depth and calibration: the entry points that turn a request into a recording.

A request (tasks and episodes per task, or episodes cycling over suites; the placements, keep, the
step limit, seed and size, a camera randomization) becomes a `Recording` (libero_sim/recording_plan.py).
Each of its episodes is recorded with the scripted policy (libero_sim/scripted_rollout.py) into its
own part, by one process or by N worker processes; when all are there the parts are merged, in the
recording's order, into `root` (libero_sim/recording_parts.py). An interrupted recording resumes:
the finished parts are kept and only the missing episodes are recorded.

Where the objects start (`placements`, libero_sim/placements.py): `fresh` samples them with the
environment's own reset (the task's BDDL regions through robosuite's placement sampler) from a seed
of (recording seed, task, episode, attempt), never from one of the packaged init states that
evaluation starts from; so an evaluation of a policy trained on it measures generalisation, not
memorisation. `wide` and placement files draw from the same seed with the regions widened, refused
likewise; `benchmark` starts from the packaged init states.
"""

from __future__ import annotations

import functools
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from tqdm.auto import tqdm

from cache_schemas.errors import DatasetError
from libero_sim.camera_shift import NamedShift, check_on_scenes
from libero_sim.placements import RECORDING_DEFAULT, NamedPlacement, check_on_tasks, resolve
from libero_sim.recording_parts import EpisodeResult, claim_parts, merge_parts, read_result
from libero_sim.recording_plan import (
    DEFAULT_KEEP,
    EPISODES,
    MAX_STEPS,
    REPO_ID,
    SEED,
    SIZE,
    SUITES,
    WORKERS,
    Episode,
    Recording,
    check_keep,
    check_max_steps,
    check_suite,
    check_task,
    scheduled_episodes,
    task_episodes,
)
from libero_sim.scripted_rollout import EpisodeRecorder
from runtime.pool import TaskPool

log = logging.getLogger(__name__)


def record_libero(
    root: Path,
    episodes: int = EPISODES,
    suites: Sequence[str] = SUITES,
    max_steps: int = MAX_STEPS,
    size: int = SIZE,
    seed: int = SEED,
    repo_id: str = REPO_ID,
    progress: bool = True,
    *,
    tasks: Sequence[tuple[str, int]] | None = None,
    episodes_per_task: int | None = None,
    placements: str | NamedPlacement = RECORDING_DEFAULT,
    keep: str = DEFAULT_KEEP,
    workers: int = WORKERS,
    camera: NamedShift = NamedShift("none"),
) -> Path:
    """Record scripted pick-and-place episodes into a new LeRobot dataset at `root` and return it.

    The episodes are `episodes_per_task` of each of `tasks`, or else `episodes` cycling over the
    pick-and-place tasks of `suites` in a seeded order (`episode_start.episode_schedule`). Under `keep`
    "successful" a failed episode is tried again from a new fresh placement (up to MAX_ATTEMPTS;
    benchmark placements have one each, and a failure there is dropped); "all" keeps every episode.
    `camera` moves the agentview camera once per episode attempt, drawn from the recording seed and
    the attempt, after the placement (libero_sim.camera_shift). `placements` is a choice's name
    (`wide` at its default radius) or a resolved one (libero_sim.placements).
    """
    if isinstance(placements, str):
        placements = resolve(placements, None, "--placements")
    check_keep(keep, "--keep")
    check_max_steps(max_steps, "--max-steps")
    if workers < 1:
        raise DatasetError(f"--workers {workers}: need at least 1")
    if tasks is not None:
        if episodes_per_task is None or episodes_per_task < 1:
            raise DatasetError("--episodes-per-task must be at least 1")
        plan = task_episodes([check_task(s, t) for s, t in tasks], episodes_per_task, placements.name)
    else:
        if episodes < 1:
            raise DatasetError(f"--episodes {episodes}: need at least 1")
        for suite in suites:
            check_suite(suite)
        plan = scheduled_episodes(suites, episodes, seed, placements.name)
    scenes = sorted({(e.suite, e.task_id) for e in plan})
    check_on_scenes(camera, scenes, "--camera-randomization")
    check_on_tasks(placements, scenes, "--placements")
    recording = Recording(
        tuple(plan), max_steps=max_steps, size=size, seed=seed, keep=keep, repo_id=repo_id, camera=camera, placements=placements
    )
    return record(root, recording, workers=workers, progress=progress)


def record(root: Path, recording: Recording, workers: int = WORKERS, progress: bool = True) -> Path:
    """Record the episodes not yet in `<root>.parts`, then merge the parts into `root`."""
    root = Path(root)
    if root.exists():
        raise DatasetError(f"{root} exists; a dataset is only written to a new folder (delete it or choose another)")
    parts = root.with_name(root.name + ".parts")
    claim_parts(parts, recording)
    results = {e: r for e in recording.episodes if (r := read_result(parts, e)) is not None}
    todo = [e for e in recording.episodes if e not in results]
    t0 = time.perf_counter()
    bar = tqdm(total=len(recording.episodes), initial=len(results), desc="episodes", unit="ep", disable=not progress)

    def done(result: EpisodeResult) -> None:
        results[result.episode] = result
        failures = sum(r.failures + (r.frames == 0) for r in results.values())
        bar.set_postfix(success=f"{sum(r.success for r in results.values())}/{len(results)}", failed_attempts=failures, refresh=False)
        bar.update(1)
        log.info(
            "%s: %d frames, success %s after %d failed attempts, %.1f s",
            result.episode.name,
            result.frames,
            result.success,
            result.failures,
            result.seconds,
        )

    if workers == 1 or len(todo) <= 1:
        recorder = EpisodeRecorder(recording, parts, progress)
        try:
            for episode in todo:
                done(recorder(episode))
        finally:
            recorder.close()
    else:
        pool = TaskPool(
            functools.partial(EpisodeRecorder, recording, parts),
            min(workers, len(todo)),
            name="recorder",
            affinity=lambda e: (e.suite, e.task_id),
        )

        def lost(episode: Episode, why: str) -> None:
            raise DatasetError(f"{episode.name}: {why}; rerun to record the missing episodes")

        pool.run(todo, done, lost)
    bar.close()
    elapsed = time.perf_counter() - t0
    ordered = [results[e] for e in recording.episodes]
    merge_parts(root, parts, recording, ordered)
    kept = sum(r.frames > 0 for r in ordered)
    attempts = sum(r.failures + 1 for r in ordered)
    successes = sum(r.success for r in ordered)
    rate = len(todo) / elapsed * 60 if todo and elapsed > 0 else 0.0
    print(
        f"recorded {len(todo)} episodes in {elapsed:.0f} s ({rate:.1f} episodes/min; {len(ordered) - len(todo)} were already there); "
        f"kept {kept} of {len(ordered)}, {successes} successful; scripted success {successes}/{attempts} attempts -> {root}",
        file=sys.stderr,
    )
    return root

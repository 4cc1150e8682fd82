"""The scripted pick-and-place policy run in the simulator, one control step at a time, and one
episode of a recording recorded with it.

The policy uses the ground-truth object geometry (move above, descend, close, lift, carry, lower,
release). Every control step becomes one frame: the observation before the step, the action taken.
An episode is placed (its packaged init state, or a fresh placement seeded by the recording seed,
the task, the slot and the attempt, never one of the packaged init states evaluation starts from),
settled, and run; under keep successful a failed attempt is tried again from a new placement. So an
episode's frames depend only on its own seed, not on the worker that recorded it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm.auto import tqdm

from libero_sim import simulator
from libero_sim.camera_shift import CameraMove, camera_record, draw
from libero_sim.dataset_layout import dataset_frame
from libero_sim.episode_start import matching_init_state, place_fresh, place_from_init_state, settle
from libero_sim.placements import objects_start, widened
from libero_sim.recording_parts import EpisodeResult, write_part
from libero_sim.recording_plan import KEEP_ALL, MAX_ATTEMPTS, Episode, Recording, placement_seed
from libero_sim.scripted_policy import LiveGeometry, PickPlaceGoal, ScriptedPickPlace, pick_place_goal

if TYPE_CHECKING:
    from libero.libero.envs import OffScreenRenderEnv

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ScriptedStep:
    """One control step of the scripted policy."""

    obs: dict[str, np.ndarray]  # observation before the action
    sim_state: np.ndarray  # flattened MuJoCo state the observation was rendered from
    action: np.ndarray  # (7,) action taken from it


def scripted_episode(env: OffScreenRenderEnv, goal: PickPlaceGoal, obs: dict[str, np.ndarray], max_steps: int) -> Iterator[ScriptedStep]:
    """Run the scripted policy from `obs`, one ScriptedStep per control step, until the task
    succeeds, the script ends, or `max_steps`. The simulator still holds a step's state while it is
    being consumed (read its cameras then); afterwards `env.check_success()` tells the outcome."""
    policy = ScriptedPickPlace(LiveGeometry(env), goal)
    for _ in range(max_steps):
        action = policy(obs)
        yield ScriptedStep(obs=obs, sim_state=env.get_sim_state(), action=action)
        obs, _, _, _ = env.step(action)
        if env.check_success() or policy.done:
            return


class EpisodeRecorder:
    """Records episodes into their part datasets; keeps the env of the task it last recorded."""

    def __init__(self, recording: Recording, parts: Path, progress: bool = False) -> None:
        self.recording, self.parts, self.progress = recording, Path(parts), progress
        self.env: OffScreenRenderEnv | None = None
        self.task: tuple[str, int] | None = None

    def __call__(self, episode: Episode) -> EpisodeResult:
        t0 = time.perf_counter()
        if self.task != (episode.suite, episode.task_id):
            self.close()
            # Soft resets: a hard one rebuilds the model from XML (seconds), and a soft one places
            # the objects from the same seeded draws (simulator.reset).
            env = simulator.make_env(episode.suite, episode.task_id, self.recording.size, hard_reset=False)
            self.env, self.task = env, (episode.suite, episode.task_id)
        failures = 0
        for attempt in range(MAX_ATTEMPTS if episode.init_index is None else 1):
            env_seed = placement_seed(self.recording.seed, episode, attempt) if episode.init_index is None else None
            camera = CameraMove(
                self.recording.camera.shift, draw(self.recording.seed, episode.suite, episode.task_id, episode.slot, attempt)
            )
            frames, objects, success = self._attempt(episode, env_seed, camera)
            if success or self.recording.keep == KEEP_ALL:
                break
            failures += 1
            log.info("%s: attempt %d failed; trying a new placement", episode.name, attempt)
        keep = success or self.recording.keep == KEEP_ALL
        moved = camera_record(self.env) if camera.shift.moves else None
        result = EpisodeResult(episode, len(frames) if keep else 0, success, failures, env_seed, objects, time.perf_counter() - t0, moved)
        write_part(self.parts, self.recording, result, frames if keep else [])
        return result

    def _attempt(self, episode: Episode, env_seed: int | None, camera: CameraMove) -> tuple[list[dict], dict[str, list[float]], bool]:
        env = self.env
        if env_seed is None:
            placed = place_from_init_state(env, episode.suite, episode.task_id, episode.init_index, self.recording.seed, camera)
        else:
            with widened(env, self.recording.placements.bands):
                placed = place_fresh(env, env_seed, camera)
        start = env.get_sim_state()
        if env_seed is not None and (same := matching_init_state(env, start, episode.suite, episode.task_id)) is not None:
            raise RuntimeError(f"{episode.name}: the fresh placement of seed {env_seed} is packaged init state {same}")
        objects = objects_start(env)
        obs = settle(env, placed)
        task = simulator.task_language(episode.suite, episode.task_id)
        frames = []
        for step in tqdm(
            scripted_episode(env, pick_place_goal(episode.suite, episode.task_id), obs, self.recording.max_steps),
            desc=episode.name,
            total=self.recording.max_steps,
            unit="step",
            leave=False,
            disable=not self.progress,
        ):
            views = simulator.camera_frames(env, step.obs)
            frames.append(dataset_frame(views, simulator.robot_state(step.obs), step.action, task))
        return frames, objects, bool(env.check_success())

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = self.task = None

"""How an episode starts in the simulator, for a recording and for an evaluation trial alike: the
objects placed (a packaged init state, or the environment's own seeded reset), the camera moved if
asked, then SETTLE_STEPS no-op steps with the gripper open. Both start here, so recorded frames and
evaluation observations of the same placement match (openpi's LIBERO protocol: reset, init state,
10 no-op steps).

Also which task and init state each episode of a suite schedule uses (`episode_schedule`), and the
check that a fresh placement is none of the packaged init states evaluation starts from.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from libero_sim import simulator
from libero_sim.camera_shift import CameraMove
from libero_sim.scripted_policy import GRIPPER_OPEN, pick_place_goal

if TYPE_CHECKING:
    from libero.libero.envs import OffScreenRenderEnv

# LIBERO's init states are not at rest (objects float or sink into the floor by centimetres);
# like LeRobot's LIBERO env, step no-op actions before the first recorded frame.
SETTLE_STEPS = 10
# A fresh placement closer than this (every object, metres) to a packaged init state's counts as
# that init state; sampled positions are continuous, so this only catches a sampler that replays them.
SAME_PLACEMENT_M = 1e-3


@dataclass(frozen=True)
class EpisodeSpec:
    """An episode started from a packaged init state: its suite, task and init state's index."""

    suite: str
    task_id: int
    init_index: int


def episode_schedule(suites: Sequence[str], episodes: int, seed: int) -> list[EpisodeSpec]:
    """Which task and init state each episode uses: the suites take turns, each cycling through
    its pick-and-place tasks in a seeded order; each pass over a suite's tasks moves on to the
    next init state. So even two episodes cover two suites."""
    rng = np.random.default_rng(seed)
    per_suite = []
    for suite in suites:
        tasks = [t for t in range(simulator.num_tasks(suite)) if pick_place_goal(suite, t) is not None]
        if not tasks:
            raise ValueError(f"{suite} has no pick-and-place task")
        per_suite.append([tasks[i] for i in rng.permutation(len(tasks))])
    first_init = int(rng.integers(1 << 16))
    specs = []
    for k in range(episodes):
        suite, tasks = suites[k % len(suites)], per_suite[k % len(suites)]
        turn = k // len(suites)
        task_id = tasks[turn % len(tasks)]
        n_init = len(simulator.init_states(suite, task_id))
        specs.append(EpisodeSpec(suite, task_id, (first_init + turn // len(tasks)) % n_init))
    return specs


def start_episode(env: OffScreenRenderEnv, spec: EpisodeSpec, seed: int, camera: CameraMove | None = None) -> dict[str, np.ndarray]:
    """Reset to the spec's packaged init state (the camera moved by `camera`, if given) and let it
    settle; returns the first observation. This is also the evaluation protocol's start of a trial
    (openpi's: reset, init state, 10 no-op steps with the gripper open), so recorded frames and
    evaluation observations match."""
    return settle(env, place_from_init_state(env, spec.suite, spec.task_id, spec.init_index, seed, camera))


def place_from_init_state(
    env: OffScreenRenderEnv, suite: str, task_id: int, init_index: int, seed: int, camera: CameraMove | None = None
) -> dict[str, np.ndarray]:
    env.seed(seed)
    with simulator.rendering(env, on=False):  # settle renders the first frame; these images are never read
        simulator.reset(env)
        if camera is not None:  # after the reset, from the nominal camera
            camera.apply(env)
        return env.set_init_state(simulator.init_states(suite, task_id)[init_index])


def place_fresh(env: OffScreenRenderEnv, env_seed: int, camera: CameraMove | None = None) -> dict[str, np.ndarray]:
    """Reset with the environment's own placement sampler, seeded (LIBERO's `seed` seeds NumPy's
    global generator, which the samplers draw from, and a soft reset draws as a hard one does),
    then move the camera, if asked."""
    env.seed(env_seed)
    with simulator.rendering(env, on=False):  # settle renders the first frame; these images are never read
        obs = simulator.reset(env)
        if camera is not None:
            camera.apply(env)
    return obs


def settle(env: OffScreenRenderEnv, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """No-op steps with the gripper open; returns the observation after them (only the last step
    renders the cameras: the others' images are never read)."""
    idle = np.zeros(simulator.ACTION_DIM)
    idle[-1] = GRIPPER_OPEN
    for step in range(SETTLE_STEPS):
        with simulator.rendering(env, on=step == SETTLE_STEPS - 1):
            obs, _, _, _ = env.step(idle)
    return obs


def matching_init_state(env: OffScreenRenderEnv, state: np.ndarray, suite: str, task_id: int) -> int | None:
    """The packaged init state whose objects all sit within SAME_PLACEMENT_M of `state`'s, if any."""
    now = simulator.free_body_positions(env, state)
    for k, packaged in enumerate(simulator.init_states(suite, task_id)):
        then = simulator.free_body_positions(env, packaged)
        if all(np.linalg.norm(now[b] - then[b]) < SAME_PLACEMENT_M for b in now):
            return k
    return None

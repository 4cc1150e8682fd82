"""Record LIBERO episodes in the real simulator into a LeRobot v3 dataset, with depth and calibration.

A scripted pick-and-place policy drives LIBERO's packaged tasks from their packaged initial states,
using the ground-truth object geometry (move above, descend, close, lift, carry, lower, release).
Every control step becomes one frame, at the control frequency (20 fps): observation before the
step, the action taken. Images and depth are pinhole-upright; per-frame K and camera-to-world follow
the camera contract, so a reader needs no flip for this source (stored_from_pinhole = none).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm.auto import tqdm

from cache_schemas.errors import DatasetError
from libero_sim import simulator
from libero_sim.scripted_policy import GRIPPER_OPEN, LiveGeometry, PickPlaceGoal, ScriptedPickPlace, pick_place_goal

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset
    from libero.libero.envs import OffScreenRenderEnv

log = logging.getLogger(__name__)

FPS = simulator.CONTROL_FREQ_HZ
# LIBERO's init states are not at rest (objects float or sink into the floor by centimetres);
# like LeRobot's LIBERO env, step no-op actions before the first recorded frame.
SETTLE_STEPS = 10
# LeRobot's lossless HEVC depth encoding (libx265 through PyAV) muxes a 1- or 2-frame video with a
# garbage decode timestamp and fails ("pts (0) < dts (...)"), 14 of 20 tries here; 3 frames never did.
MIN_EPISODE_FRAMES = 3


def dataset_features(size: int) -> dict[str, dict]:
    """The LeRobot features of a LIBERO recording (keys are the dataset contract of this source)."""
    features: dict[str, dict] = {}
    for camera in simulator.CAMERAS:
        features[f"observation.images.{camera}"] = {
            "dtype": "video",
            "shape": (size, size, 3),
            "names": ["height", "width", "channels"],
        }
        features[f"observation.depth.{camera}"] = {
            "dtype": "video",
            "shape": (size, size, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},  # LeRobot 0.6.1: 12-bit log-quantised lossless HEVC
        }
        # Flat vectors: LeRobot's stats reject 2-D per-frame features, and a key containing
        # "image" would be taken for an image.
        features[f"observation.calib.{camera}.intrinsics"] = {"dtype": "float32", "shape": (9,), "names": None}
        features[f"observation.calib.{camera}.extrinsics"] = {"dtype": "float32", "shape": (16,), "names": None}
    features["observation.state"] = {"dtype": "float32", "shape": (simulator.STATE_DIM,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (simulator.ACTION_DIM,), "names": None}
    return features


def dataset_frame(
    frames: dict[str, simulator.CameraFrame], state: np.ndarray, action: np.ndarray, task: str
) -> dict[str, object]:
    """One `add_frame` dict from the cameras and robot state of a step and the action taken."""
    frame: dict[str, object] = {}
    for camera, view in frames.items():
        frame[f"observation.images.{camera}"] = view.rgb
        frame[f"observation.depth.{camera}"] = view.depth[..., None]  # float32 metres
        frame[f"observation.calib.{camera}.intrinsics"] = view.K.astype(np.float32).reshape(9)
        frame[f"observation.calib.{camera}.extrinsics"] = view.c2w.astype(np.float32).reshape(16)
    frame["observation.state"] = np.asarray(state, dtype=np.float32)
    frame["action"] = np.asarray(action, dtype=np.float32)
    frame["task"] = task
    return frame


@contextlib.contextmanager
def partial_dataset(root: Path, repo_id: str, size: int) -> Iterator[LeRobotDataset]:
    """A LeRobot dataset written under `<root>.partial` and renamed to `root` once finalized, so an
    interrupted recording never leaves a folder that looks finished."""
    import av.logging
    from lerobot.configs.video import DepthEncoderConfig
    from lerobot.datasets import LeRobotDataset

    # FFmpeg, x265 and SVT-AV1 report every encoded file on stderr, burying the progress bars.
    av.logging.set_level(av.logging.ERROR)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only
    depth_encoder = DepthEncoderConfig()
    depth_encoder.extra_options["x265-params"] += ":log-level=error"
    root = Path(root)
    if root.exists():
        raise DatasetError(f"{root} exists; a dataset is only written to a new folder (delete it or choose another)")
    partial = root.with_name(root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)  # left by an interrupted run; never resumed
    root.parent.mkdir(parents=True, exist_ok=True)
    dataset = LeRobotDataset.create(
        repo_id, FPS, dataset_features(size), root=partial, use_videos=True, video_backend="pyav", depth_encoder=depth_encoder
    )
    yield dataset
    dataset.finalize()
    partial.rename(root)


@dataclass(frozen=True)
class EpisodeSpec:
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


def start_episode(env: OffScreenRenderEnv, spec: EpisodeSpec, seed: int) -> dict[str, np.ndarray]:
    """Reset to the spec's packaged init state and let it settle; returns the first observation.
    This is also the evaluation protocol's start of a trial (openpi's: reset, init state, 10 no-op
    steps with the gripper open), so recorded frames and evaluation observations match."""
    env.seed(seed)
    env.reset()
    obs = env.set_init_state(simulator.init_states(spec.suite, spec.task_id)[spec.init_index])
    idle = np.zeros(simulator.ACTION_DIM)
    idle[-1] = GRIPPER_OPEN
    for _ in range(SETTLE_STEPS):
        obs, _, _, _ = env.step(idle)
    return obs


@dataclass(frozen=True)
class Step:
    obs: dict[str, np.ndarray]  # observation before the action
    sim_state: np.ndarray  # flattened MuJoCo state the observation was rendered from
    action: np.ndarray  # (7,) action taken from it


def scripted_episode(
    env: OffScreenRenderEnv, goal: PickPlaceGoal, obs: dict[str, np.ndarray], max_steps: int
) -> Iterator[Step]:
    """Run the scripted policy from `obs`, one Step per control step, until the task succeeds,
    the script ends, or `max_steps`. The simulator still holds a step's state while it is being
    consumed (read its cameras then); afterwards `env.check_success()` tells the outcome."""
    policy = ScriptedPickPlace(LiveGeometry(env), goal)
    for _ in range(max_steps):
        action = policy(obs)
        yield Step(obs=obs, sim_state=env.get_sim_state(), action=action)
        obs, _, _, _ = env.step(action)
        if env.check_success() or policy.done:
            return


def record_libero(
    root: Path,
    episodes: int,
    suites: Sequence[str] = ("libero_object", "libero_spatial"),
    max_steps: int = 220,
    size: int = 256,
    seed: int = 0,
    repo_id: str = "g3vla/libero_sim",
    progress: bool = True,
) -> Path:
    """Record `episodes` scripted pick-and-place episodes into a new LeRobot dataset at `root`.

    Tasks and init states cycle deterministically from `seed` (see `episode_schedule`); every
    episode is kept, successful or not (the geometry is valid either way), and the success rate is
    logged. Returns `root`.
    """
    if max_steps < MIN_EPISODE_FRAMES:
        raise DatasetError(f"--max-steps {max_steps}: an episode needs at least {MIN_EPISODE_FRAMES} frames (LeRobot's depth video encoder fails on fewer)")
    root = Path(root)
    schedule = episode_schedule(suites, episodes, seed)
    env: OffScreenRenderEnv | None = None
    current: tuple[str, int] | None = None
    successes = 0
    try:
        with partial_dataset(root, repo_id, size) as dataset:
            bar = tqdm(schedule, desc="episodes", unit="ep", disable=not progress)
            for k, spec in enumerate(bar):
                t0 = time.perf_counter()
                if current != (spec.suite, spec.task_id):
                    if env is not None:
                        env.close()
                    env, current = simulator.make_env(spec.suite, spec.task_id, size), (spec.suite, spec.task_id)
                t1 = time.perf_counter()
                obs = start_episode(env, spec, seed)
                t2 = time.perf_counter()
                task = simulator.task_language(spec.suite, spec.task_id)
                goal = pick_place_goal(spec.suite, spec.task_id)
                n_frames = 0
                for step in tqdm(
                    scripted_episode(env, goal, obs, max_steps),
                    desc="steps", total=max_steps, unit="step", leave=False, disable=not progress,
                ):
                    frames = simulator.camera_frames(env, step.obs)
                    dataset.add_frame(dataset_frame(frames, simulator.robot_state(step.obs), step.action, task))
                    n_frames += 1
                success = env.check_success()
                t3 = time.perf_counter()
                dataset.save_episode()
                t4 = time.perf_counter()
                successes += success
                bar.set_postfix(success=f"{successes}/{k + 1}")
                log.info(
                    "episode %d %s task %d init %d: %d frames, success %s; env %.1f s, reset %.1f s, "
                    "steps %.1f s (%.0f ms/step), save %.1f s",
                    k, spec.suite, spec.task_id, spec.init_index, n_frames, success,
                    t1 - t0, t2 - t1, t3 - t2, 1000 * (t3 - t2) / max(n_frames, 1), t4 - t3,
                )
    finally:
        if env is not None:
            env.close()
    log.info("recorded %d episodes into %s; scripted policy succeeded in %d", episodes, root, successes)
    return root

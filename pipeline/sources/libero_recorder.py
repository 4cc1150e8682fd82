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
import shutil
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm.auto import tqdm

from pipeline.sources import libero_sim

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset
    from libero.libero.envs import OffScreenRenderEnv

log = logging.getLogger(__name__)

FPS = libero_sim.CONTROL_FREQ_HZ
# LIBERO's init states are not at rest (objects float or sink into the floor by centimetres);
# like LeRobot's LIBERO env, step no-op actions before the first recorded frame.
SETTLE_STEPS = 10
_OPEN, _CLOSE = -1.0, 1.0


def dataset_features(size: int) -> dict[str, dict]:
    """The LeRobot features of a LIBERO recording (keys are the dataset contract of this source)."""
    features: dict[str, dict] = {}
    for camera in libero_sim.CAMERAS:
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
    features["observation.state"] = {"dtype": "float32", "shape": (libero_sim.STATE_DIM,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (libero_sim.ACTION_DIM,), "names": None}
    return features


def dataset_frame(
    frames: dict[str, libero_sim.CameraFrame], state: np.ndarray, action: np.ndarray, task: str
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
    from lerobot.datasets import LeRobotDataset

    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} exists; the recorder writes a new dataset only")
    partial = root.with_name(root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)  # left by an interrupted run; never resumed
    root.parent.mkdir(parents=True, exist_ok=True)
    dataset = LeRobotDataset.create(
        repo_id, FPS, dataset_features(size), root=partial, use_videos=True, video_backend="pyav"
    )
    yield dataset
    dataset.finalize()
    partial.rename(root)


@dataclass(frozen=True)
class EpisodeSpec:
    suite: str
    task_id: int
    init_index: int


@dataclass(frozen=True)
class PickPlaceGoal:
    relation: str  # "on" or "in"
    picked: str  # object to pick
    target: str  # object or fixture to put it on or in
    region: str | None  # the target's containment-region site for "in", else None


def pick_place_goal(suite: str, task_id: int) -> PickPlaceGoal | None:
    """The task's goal when it is one pick-and-place, else None.

    A goal region such as "basket_1_contain_region" belongs to the object whose name prefixes it.
    """
    goal = libero_sim.goal_predicates(suite, task_id)
    if len(goal) != 1 or len(goal[0]) != 3 or goal[0][0] not in ("on", "in"):
        return None
    relation, picked, target = goal[0]
    owner = libero_sim.entity_of(suite, task_id, target)
    return PickPlaceGoal(
        relation=relation,
        picked=libero_sim.entity_of(suite, task_id, picked),
        target=owner,
        region=target if target != owner else None,
    )


def episode_schedule(suites: Sequence[str], episodes: int, seed: int) -> list[EpisodeSpec]:
    """Which task and init state each episode uses: the suites take turns, each cycling through
    its pick-and-place tasks in a seeded order; each pass over a suite's tasks moves on to the
    next init state. So even two episodes cover two suites."""
    rng = np.random.default_rng(seed)
    per_suite = []
    for suite in suites:
        tasks = [t for t in range(libero_sim.num_tasks(suite)) if pick_place_goal(suite, t) is not None]
        if not tasks:
            raise ValueError(f"{suite} has no pick-and-place task")
        per_suite.append([tasks[i] for i in rng.permutation(len(tasks))])
    first_init = int(rng.integers(1 << 16))
    specs = []
    for k in range(episodes):
        suite, tasks = suites[k % len(suites)], per_suite[k % len(suites)]
        turn = k // len(suites)
        task_id = tasks[turn % len(tasks)]
        n_init = len(libero_sim.init_states(suite, task_id))
        specs.append(EpisodeSpec(suite, task_id, (first_init + turn // len(tasks)) % n_init))
    return specs


def _orientation_error(target: np.ndarray, current_quat: np.ndarray) -> np.ndarray:
    """World-frame axis-angle rotating the current eef orientation onto `target` (3x3)."""
    from robosuite.utils.transform_utils import mat2quat, quat2axisangle, quat2mat

    return quat2axisangle(mat2quat(target @ quat2mat(current_quat).T))


class ScriptedPickPlace:
    """Pick one object and put it on or into another, from ground-truth geometry.

    Phases: above the grasp point, down to it, close, lift, carry above the target, lower, open,
    retreat. Actions are delta-position OSC commands (LIBERO scales 1.0 to 5 cm) clipped to
    [-1, 1]; the orientation is held at its start value, so the fingers stay along the world y
    axis, where LIBERO's Panda starts. Geometry comes from the objects' rendered vertices.
    """

    HOVER = 0.10  # metres above the grasp point before descending
    CLEARANCE = 0.06  # metres between the carried object's bottom and the target's top
    RELEASE_GAP = 0.02  # metres between the object's bottom and what it is put on, at release
    WIDE = 0.09  # objects wider than this along the finger axis are grasped at the rim
    RIM_INSET = 0.015  # metres from the outer rim to the grasp point of a wide object
    GAIN = 1.0 / 0.05  # position error to action: 1.0 commands LIBERO's full 5 cm step
    ROT_GAIN = 1.0 / 0.5  # rotation error to action: 1.0 commands LIBERO's full 0.5 rad step
    GRIP_STEPS = 15  # steps the fingers need to close or open
    MAX_PHASE_STEPS = 60  # a motion that has not converged by then is given up as blocked
    MISSED_GRASP = 0.0015  # metres from a finger's closed stop below which it holds nothing

    def __init__(self, env: OffScreenRenderEnv, goal: PickPlaceGoal) -> None:
        self.env = env
        self.goal = goal
        self.phase = "approach"
        self.phase_steps = 0
        self.orientation: np.ndarray | None = None
        self.grasp: np.ndarray | None = None
        self.hold_offset = 0.0  # eef height above the picked object's bottom once grasped
        self.carry_z = self.release_z = 0.0
        self.place_xy: np.ndarray | None = None

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def _bounds(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        points = libero_sim.object_vertices(self.env, name)
        return points.min(axis=0), points.max(axis=0)

    def _grasp_candidates(self) -> list[np.ndarray]:
        """Grasp points, most central first: along a narrow object's length, or at either end of
        a wide object's rim along the finger axis (the fingers straddle the wall)."""
        lo, hi = self._bounds(self.goal.picked)
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        if 2 * half[1] > self.WIDE:
            rim = half[1] - self.RIM_INSET
            return [np.array([centre[0], centre[1] + side * rim, hi[2] - 0.02]) for side in (-1.0, 1.0)]
        z = hi[2] - min(0.035, half[2])
        slide = max(0.0, half[0] - 0.015)
        return [np.array([centre[0] + t * slide, centre[1], z]) for t in (0.0, -0.5, 0.5, -1.0, 1.0)]

    def _grasp_point(self, eef: np.ndarray) -> np.ndarray:
        """The candidate grasp where the gripper would overlap other things least."""
        gripper = libero_sim.gripper_vertices(self.env) - eef
        obstacles = [self._bounds(n) for n in libero_sim.entity_names(self.env) if n != self.goal.picked]

        def overlap(grasp: np.ndarray) -> int:
            moved = gripper + grasp
            return sum(int(np.all((moved > lo - 0.005) & (moved < hi + 0.005), axis=1).sum()) for lo, hi in obstacles)

        return min(self._grasp_candidates(), key=overlap)

    def _plan_place(self, eef: np.ndarray) -> None:
        """Where to carry and release the grasped object: heights for the eef, and the point over
        which the object's origin must go (LIBERO's "on" wants the two origins within 3 cm, "in"
        wants the picked origin inside the region box)."""
        self.hold_offset = eef[2] - self._bounds(self.goal.picked)[0][2]
        _, hi = self._bounds(self.goal.target)
        self.carry_z = hi[2] + self.CLEARANCE + self.hold_offset
        if self.goal.region is None:
            self.place_xy = None  # the target's origin, read from each observation
            self.release_z = hi[2] + self.RELEASE_GAP + self.hold_offset
        else:
            # Lower into the containment region rather than dropping from above its rim.
            lo, region_hi = libero_sim.site_bounds(self.env, self.goal.region)
            self.place_xy = (lo[:2] + region_hi[:2]) / 2
            self.release_z = lo[2] + self.RELEASE_GAP + self.hold_offset

    def _above_place(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """eef xy that puts the held object's origin over the place point."""
        place = obs[f"{self.goal.target}_pos"][:2] if self.place_xy is None else self.place_xy
        return place + obs["robot0_eef_pos"][:2] - obs[f"{self.goal.picked}_pos"][:2]

    def _next(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0

    def _reached(self, goal: np.ndarray, eef: np.ndarray, tolerance: float) -> bool:
        return bool(np.linalg.norm(goal - eef) < tolerance or self.phase_steps > self.MAX_PHASE_STEPS)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        from robosuite.utils.transform_utils import quat2mat

        eef, quat = obs["robot0_eef_pos"], obs["robot0_eef_quat"]
        if self.orientation is None:
            self.orientation = quat2mat(quat)
        self.phase_steps += 1
        goal, grip = eef, _OPEN
        if self.phase == "approach":
            if self.grasp is None:  # nothing has touched the object yet, so plan once
                self.grasp = self._grasp_point(eef)
            goal = self.grasp + np.array([0.0, 0.0, self.HOVER])
            if self._reached(goal, eef, 0.01):
                self._next("descend")
        elif self.phase == "descend":
            goal = self.grasp
            if self._reached(goal, eef, 0.006):
                self._next("close")
        elif self.phase == "close":
            goal, grip = self.grasp, _CLOSE
            if self.phase_steps >= self.GRIP_STEPS:
                self._plan_place(eef)
                # A finger that closed all the way holds nothing (the other may be stuck on
                # something); carrying on would only wave the arm around.
                left, right = obs["robot0_gripper_qpos"]
                self._next("lift" if min(left, -right) > self.MISSED_GRASP else "retreat")
        elif self.phase in ("lift", "carry", "lower"):
            grip = _CLOSE
            above = self._above_place(obs)
            goal = {
                "lift": np.array([eef[0], eef[1], max(self.carry_z, self.grasp[2] + self.HOVER)]),
                "carry": np.array([above[0], above[1], self.carry_z]),
                "lower": np.array([above[0], above[1], self.release_z]),
            }[self.phase]
            if self._reached(goal, eef, 0.015):
                self._next({"lift": "carry", "carry": "lower", "lower": "release"}[self.phase])
        elif self.phase == "release":
            if self.phase_steps >= self.GRIP_STEPS:
                self._next("retreat")
        elif self.phase == "retreat":
            goal = eef + np.array([0.0, 0.0, 0.05])
            if self.phase_steps >= 10:
                self._next("done")
        action = np.zeros(libero_sim.ACTION_DIM)
        action[:3] = (goal - eef) * self.GAIN
        action[3:6] = _orientation_error(self.orientation, quat) * self.ROT_GAIN
        action[6] = grip
        return np.clip(action, -1.0, 1.0)


def start_episode(env: OffScreenRenderEnv, spec: EpisodeSpec, seed: int) -> dict[str, np.ndarray]:
    """Reset to the spec's packaged init state and let it settle; returns the first observation."""
    env.seed(seed)
    env.reset()
    obs = env.set_init_state(libero_sim.init_states(spec.suite, spec.task_id)[spec.init_index])
    idle = np.zeros(libero_sim.ACTION_DIM)
    idle[-1] = _OPEN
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
    policy = ScriptedPickPlace(env, goal)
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
                    env, current = libero_sim.make_env(spec.suite, spec.task_id, size), (spec.suite, spec.task_id)
                t1 = time.perf_counter()
                obs = start_episode(env, spec, seed)
                t2 = time.perf_counter()
                task = libero_sim.task_language(spec.suite, spec.task_id)
                goal = pick_place_goal(spec.suite, spec.task_id)
                n_frames = 0
                for step in tqdm(
                    scripted_episode(env, goal, obs, max_steps),
                    desc="steps", total=max_steps, unit="step", leave=False, disable=not progress,
                ):
                    frames = libero_sim.camera_frames(env, step.obs)
                    dataset.add_frame(dataset_frame(frames, libero_sim.robot_state(step.obs), step.action, task))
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

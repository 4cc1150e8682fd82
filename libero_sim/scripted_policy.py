"""A scripted pick-and-place policy for LIBERO's packaged tasks, from ground-truth geometry."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from libero_sim import simulator

if TYPE_CHECKING:
    from libero.libero.envs import OffScreenRenderEnv

GRIPPER_OPEN, GRIPPER_CLOSED = -1.0, 1.0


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
    goal = simulator.goal_predicates(suite, task_id)
    if len(goal) != 1 or len(goal[0]) != 3 or goal[0][0] not in ("on", "in"):
        return None
    relation, picked, target = goal[0]
    owner = simulator.entity_of(suite, task_id, target)
    return PickPlaceGoal(
        relation=relation,
        picked=simulator.entity_of(suite, task_id, picked),
        target=owner,
        region=target if target != owner else None,
    )


class SceneGeometry(Protocol):
    """What the scripted policy reads about the scene besides the observation, at the current step."""

    def entity_names(self) -> list[str]: ...

    def bounds(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World (low, high) corners of an object's or fixture's rendered vertices."""

    def gripper_points(self) -> np.ndarray:
        """(N, 3) world points spanning the gripper's collision shape."""

    def site_bounds(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World (low, high) corners of a box site such as a containment region."""


class LiveGeometry:
    """SceneGeometry read from a running env (in-process: the recorder, the reference rollout)."""

    def __init__(self, env: OffScreenRenderEnv) -> None:
        self.env = env

    def entity_names(self) -> list[str]:
        return simulator.entity_names(self.env)

    def bounds(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        points = simulator.object_vertices(self.env, name)
        return points.min(axis=0), points.max(axis=0)

    def gripper_points(self) -> np.ndarray:
        return simulator.gripper_vertices(self.env)

    def site_bounds(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        return simulator.site_bounds(self.env, name)


def _orientation_error(target: np.ndarray, current_quat: np.ndarray) -> np.ndarray:
    """World-frame axis-angle rotating the current eef orientation onto `target` (3x3)."""
    from robosuite.utils.transform_utils import mat2quat, quat2axisangle, quat2mat

    return quat2axisangle(mat2quat(target @ quat2mat(current_quat).T))


class ScriptedPickPlace:
    """Pick one object and put it on or into another, from ground-truth geometry.

    Phases: above the grasp point, down to it, close, lift, carry above the target, lower, open,
    retreat. Actions are delta-position OSC commands (LIBERO scales 1.0 to 5 cm) clipped to
    [-1, 1]; the orientation is held at its start value, so the fingers stay along the world y
    axis, where LIBERO's Panda starts. Geometry comes from the objects' rendered vertices, read
    through `scene` (a live env, or a snapshot that travelled with the observation).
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

    def __init__(self, scene: SceneGeometry, goal: PickPlaceGoal) -> None:
        self.scene = scene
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
        return self.scene.bounds(name)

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
        gripper = self.scene.gripper_points() - eef
        obstacles = [self._bounds(n) for n in self.scene.entity_names() if n != self.goal.picked]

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
            lo, region_hi = self.scene.site_bounds(self.goal.region)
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
        goal, grip = eef, GRIPPER_OPEN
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
            goal, grip = self.grasp, GRIPPER_CLOSED
            if self.phase_steps >= self.GRIP_STEPS:
                self._plan_place(eef)
                # A finger that closed all the way holds nothing (the other may be stuck on
                # something); carrying on would only wave the arm around.
                left, right = obs["robot0_gripper_qpos"]
                self._next("lift" if min(left, -right) > self.MISSED_GRASP else "retreat")
        elif self.phase in ("lift", "carry", "lower"):
            grip = GRIPPER_CLOSED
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
        action = np.zeros(simulator.ACTION_DIM)
        action[:3] = (goal - eef) * self.GAIN
        action[3:6] = _orientation_error(self.orientation, quat) * self.ROT_GAIN
        action[6] = grip
        return np.clip(action, -1.0, 1.0)

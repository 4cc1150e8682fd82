"""The LIBERO calibration table, generated from the simulator (`g3vla-cache libero-calibration`).

The public LIBERO datasets carry no calibration, but all of it is recoverable (docs/design.md,
"Facts the code relies on"):
- the agentview camera is fixed per scene, set in each LIBERO problem class; instantiating every
  packaged task and reading the camera gives its K and camera-to-world;
- the wrist camera is rigidly mounted on the robot's hand, whose pose the datasets' state records:
  state[0:3] is the grip site's world position, state[3:6] the hand body's orientation as axis-angle
  (robosuite's quat2axisangle of the xyzw quaternion). The robot model gives the hand-to-camera
  transform and the grip site's offset in the hand frame; together they are the hand-eye transform
  ee_from_camera, where the end-effector frame is (grip site position, hand orientation).

The table file is shipped as cache_schemas/builtin_profiles/tables/libero_calibration.json and read
by the built-in profiles libero_hub and libero_openpi.
"""

from __future__ import annotations

import importlib.metadata
import json
import re
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from libero_sim import simulator

TABLE_NAME = "libero_calibration"
IMAGE_SIZE = (256, 256)  # (height, width) of the public LIBERO datasets' frames; K scales exactly to others
_VERSIONED = ("hf-libero", "robosuite", "mujoco")


def all_tasks() -> list[tuple[str, int]]:
    return [(suite, t) for suite in simulator.PACKAGED_SUITES for t in range(simulator.num_tasks(suite))]


def _pose(xpos: np.ndarray, xmat: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = np.asarray(xmat, dtype=np.float64).reshape(3, 3)
    pose[:3, 3] = xpos
    return pose


def agentview_entry(env, suite: str, task_id: int) -> dict:
    """The task's agentview camera as the recorder sees it: pinhole K at IMAGE_SIZE, c2w in OpenCV axes."""
    from robosuite.utils.camera_utils import get_camera_extrinsic_matrix, get_camera_intrinsic_matrix

    sim = env.sim
    camera = simulator.CAMERAS["agentview"]
    return {
        "suite": suite,
        "task_id": task_id,
        "instructions": list(simulator.task_instructions(suite, task_id)),
        "scene": simulator.scene_class(suite, task_id),
        "K": np.asarray(get_camera_intrinsic_matrix(sim, camera, *IMAGE_SIZE), dtype=np.float64).tolist(),
        "c2w": np.asarray(get_camera_extrinsic_matrix(sim, camera), dtype=np.float64).tolist(),
    }


def wrist_hand_eye(env) -> dict:
    """The wrist camera's hand-eye constants, read from the robot model at the env's current state
    (they are rigid, so any state gives the same ones)."""
    from robosuite.utils.camera_utils import get_camera_extrinsic_matrix, get_camera_intrinsic_matrix

    sim, robot = env.sim, env.robots[0]
    hand = sim.model.body_name2id(robot.robot_model.eef_name)  # robot0_eef_quat is this body's orientation
    site = sim.model.site_name2id(robot.gripper.important_sites["grip_site"])  # robot0_eef_pos is this site
    camera = simulator.CAMERAS["wrist"]
    world_hand = _pose(sim.data.body_xpos[hand], sim.data.body_xmat[hand])
    hand_from_camera = np.linalg.inv(world_hand) @ np.asarray(get_camera_extrinsic_matrix(sim, camera), dtype=np.float64)
    grip_site_in_hand = world_hand[:3, :3].T @ (sim.data.site_xpos[site] - world_hand[:3, 3])
    hand_from_ee = np.eye(4)
    hand_from_ee[:3, 3] = grip_site_in_hand  # the grip site is fixed in the hand, with the hand's axes
    return {
        "robot": robot.name,  # the arm's mount differs between scenes
        "hand_body": robot.robot_model.eef_name,
        "grip_site": robot.gripper.important_sites["grip_site"],
        "camera": camera,
        "K": np.asarray(get_camera_intrinsic_matrix(sim, camera, *IMAGE_SIZE), dtype=np.float64).tolist(),
        "ee_from_camera": (np.linalg.inv(hand_from_ee) @ hand_from_camera).tolist(),
        "hand_from_camera": hand_from_camera.tolist(),
        "grip_site_in_hand": grip_site_in_hand.tolist(),
    }


def generate_table(tasks: Iterable[tuple[str, int]] | None = None, progress: bool = True) -> dict:
    """The calibration table of `tasks` (default: every packaged task of every suite)."""
    tasks = list(all_tasks() if tasks is None else tasks)
    entries, hand_eye, robots = [], None, set()
    for suite, task_id in tqdm(tasks, desc="LIBERO tasks", unit="task", disable=not progress):
        env = simulator.make_model_env(suite, task_id)
        try:
            env.reset()
            entries.append(agentview_entry(env, suite, task_id))
            found = wrist_hand_eye(env)
        finally:
            env.close()
        # Scenes mount the arm differently (MountedPanda, OnTheGroundPanda); the hand, its camera
        # and the gripper must be the same in all of them, or one hand-eye transform cannot hold.
        robots.add(found.pop("robot"))
        if hand_eye is None:
            hand_eye = found
        elif not all(np.allclose(found[k], hand_eye[k], rtol=0, atol=1e-9) for k in ("K", "ee_from_camera")):
            raise RuntimeError(f"{suite} task {task_id}: the wrist camera's hand-eye transform differs from the other tasks'")
    hand_eye = {"robots": sorted(robots), **hand_eye}
    return {
        "name": TABLE_NAME,
        "generated_by": "g3vla-cache libero-calibration (libero_sim/calibration_tables.py)",
        "simulator": {name: importlib.metadata.version(name) for name in _VERSIONED},
        "image_size": list(IMAGE_SIZE),
        "conventions": "K: pixel centres at +0.5; c2w and ee_from_camera: OpenCV camera axes, LIBERO world frame, metres; "
        "end effector: origin robot0_eef_pos (grip site), axes of robot0_eef_quat (hand body)",
        "per_task": {"agentview": {"tasks": entries}},
        "hand_eye": {"wrist": hand_eye},
    }


def write_table(table: dict, path: Path) -> Path:
    """Write atomically, so an interrupted run never leaves half a table where a profile reads it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    # One line per matrix row and per list of names, so the file reads as a table.
    text = re.sub(r"\[\s+([^\[\]{}]*?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", json.dumps(table, indent=1))
    tmp.write_text(text + "\n")
    tmp.replace(path)
    return path

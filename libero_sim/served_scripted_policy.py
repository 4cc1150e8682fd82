"""The scripted pick-and-place policy behind the policy server, so the evaluation harness can be
checked against a policy whose success is known (`g3vla-serve --policy scripted`).

The script reads ground truth a camera cannot give: object poses and extents, the gripper's
shape, the goal region. Its metadata says `privileged: True`, and only then does a client add
that ground truth to each observation under `observation/privileged/` (`privileged_observation`).

How a closed-loop controller is driven through a chunked protocol: the script decides each action
from the observation of that step, so it answers with a chunk of one action
(`action_horizon: 1`). The client executes min(5, len(chunk)) actions per request, so here it
asks at every step and the served rollout takes exactly the actions of the in-process one. A
longer chunk would have to be computed open loop from one observation, which is another policy
whose success is not the recorded one. The controller is stateful (its phase, its grasp plan):
one controller per episode, keyed by `observation/privileged/episode`, which the client makes
unique per trial; the oldest controllers are dropped beyond `MAX_EPISODES`.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import TYPE_CHECKING, Any

import numpy as np

from cache_schemas.observation import PRIVILEGED_PREFIX
from libero_sim import simulator
from libero_sim.scripted_policy import LiveGeometry, ScriptedPickPlace, pick_place_goal

if TYPE_CHECKING:
    from libero.libero.envs import OffScreenRenderEnv

PREFIX = PRIVILEGED_PREFIX
# Low-dimensional env observations the script reads besides the objects' positions.
ROBOT_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
MAX_EPISODES = 256  # controllers kept at once: far more than the clients a server serves


def privileged_observation(
    env: OffScreenRenderEnv, obs: dict[str, np.ndarray], suite: str, task_id: int, episode: str, first: bool
) -> dict[str, Any]:
    """The ground truth the scripted policy needs at this step, as wire keys under PREFIX: the
    task, an episode id, the robot's and the entities' low-dimensional observations, the bounds of
    the picked object and its target, the goal region's bounds; on the episode's first request
    also every entity's bounds and the gripper's points (the script plans its grasp there, once:
    reading every mesh at every step would cost as much as the physics). Read from the same
    simulator state the policy would read in process, so the served actions are the same."""
    scene = LiveGeometry(env)
    goal = pick_place_goal(suite, task_id)
    if goal is None:
        raise ValueError(f"{suite} task {task_id} is not a single pick-and-place; the scripted policy cannot do it")
    names = scene.entity_names()
    out: dict[str, Any] = {f"{PREFIX}suite": suite, f"{PREFIX}task_id": int(task_id), f"{PREFIX}episode": episode}
    for key in (*ROBOT_KEYS, *(f"{n}_pos" for n in names)):
        if key in obs:
            out[f"{PREFIX}obs/{key}"] = np.asarray(obs[key], dtype=np.float64)
    for name in names if first else (goal.picked, goal.target):
        out[f"{PREFIX}bounds/{name}"] = np.stack(scene.bounds(name))
    if first:
        out[f"{PREFIX}gripper_points"] = np.asarray(scene.gripper_points(), dtype=np.float64)
    if goal.region is not None:
        out[f"{PREFIX}site_bounds/{goal.region}"] = np.stack(scene.site_bounds(goal.region))
    return out


def _field(observation: dict[str, Any], key: str) -> Any:
    try:
        return observation[PREFIX + key]
    except KeyError:
        raise ValueError(
            f"the scripted policy needs {PREFIX}{key}: the client must send privileged observations when the metadata asks"
        ) from None


class SnapshotGeometry:
    """SceneGeometry from the privileged keys of one observation."""

    def __init__(self, observation: dict[str, Any]) -> None:
        self._obs = observation

    def entity_names(self) -> list[str]:
        _field(self._obs, "gripper_points")  # only a first request carries every entity
        start = f"{PREFIX}bounds/"
        return [k[len(start) :] for k in self._obs if k.startswith(start)]

    def bounds(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.asarray(_field(self._obs, f"bounds/{name}"), dtype=np.float64)
        return lo, hi

    def gripper_points(self) -> np.ndarray:
        return np.asarray(_field(self._obs, "gripper_points"), dtype=np.float64)

    def site_bounds(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = np.asarray(_field(self._obs, f"site_bounds/{name}"), dtype=np.float64)
        return lo, hi


class ServedScriptedPolicy:
    """ScriptedPickPlace as a served policy: `.metadata`, `.infer(wire map) -> {"actions": (1, 7)
    float32}`, and `.infer_batch(observations, noise_seeds)` for serving/server.py, whose decoded
    observations carry the privileged keys in `.privileged`."""

    def __init__(self) -> None:
        self.metadata: dict[str, Any] = {
            "policy": "scripted",
            "cameras": [],  # the script reads no image: its trials render only for their videos
            "state_dim": simulator.STATE_DIM,
            "action_dim": simulator.ACTION_DIM,
            "action_horizon": 1,
            "privileged": True,
        }
        self._controllers: OrderedDict[str, ScriptedPickPlace] = OrderedDict()
        self._lock = threading.Lock()  # a server may call infer from several connections at once

    def _controller(self, observation: dict[str, Any]) -> ScriptedPickPlace:
        episode = str(_field(observation, "episode"))
        with self._lock:
            controller = self._controllers.get(episode)
            if controller is None:
                suite, task_id = str(_field(observation, "suite")), int(_field(observation, "task_id"))
                goal = pick_place_goal(suite, task_id)
                if goal is None:
                    raise ValueError(f"{suite} task {task_id} is not a single pick-and-place; the scripted policy cannot do it")
                controller = self._controllers[episode] = ScriptedPickPlace(SnapshotGeometry(observation), goal)
                while len(self._controllers) > MAX_EPISODES:
                    self._controllers.popitem(last=False)
            self._controllers.move_to_end(episode)
            return controller

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        controller = self._controller(observation)
        controller.scene = SnapshotGeometry(observation)  # this step's ground truth
        start = f"{PREFIX}obs/"
        obs = {k[len(start) :]: np.asarray(v) for k, v in observation.items() if k.startswith(start)}
        action = controller(obs)
        return {"actions": action.astype(np.float32)[None]}

    def infer_batch(self, observations: list[Any], noise_seeds: list[int | None] | None = None) -> list[dict[str, Any]]:
        return [self.infer(o.privileged) for o in observations]  # deterministic: no noise to seed

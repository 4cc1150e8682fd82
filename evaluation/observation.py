"""The observation a client sends, in the server's wire format: each camera of the server's
metadata as the upright pinhole image with its K and camera-to-world, read from the simulator by
`libero_sim.simulator.camera_frames` exactly as the recorder reads it (so training and evaluation
see the same camera), the 8-dim state as the LIBERO datasets build it, the task's language."""

from __future__ import annotations

from collections.abc import Collection, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from cache_schemas.observation import MID_GREY
from evaluation.protocol import EvaluationError
from libero_sim import simulator

if TYPE_CHECKING:
    from libero.libero.envs import OffScreenRenderEnv


def server_cameras(metadata: dict[str, Any]) -> list[str]:
    """The cameras a server wants, checked against the ones the simulator renders. A privileged
    policy (one that reads the simulator's state, as the scripted one does) may want none."""
    cameras = list(metadata.get("cameras") or [])
    unknown = [c for c in cameras if c not in simulator.CAMERAS]
    if unknown or not (cameras or metadata.get("privileged")):
        raise EvaluationError(f"the policy server asks for cameras {cameras}; the LIBERO client renders {', '.join(simulator.CAMERAS)}")
    return cameras


def wire_observation(
    env: OffScreenRenderEnv, obs: dict[str, np.ndarray], cameras: Sequence[str], prompt: str, withhold: Collection[str] = ()
) -> tuple[dict[str, Any], dict[str, simulator.CameraFrame]]:
    """(the request, the camera frames it was made from) for the env's current observation; each
    camera in `withhold` is sent as a mid-grey image of its size with its true K and pose
    (evaluation/withhold.py). The frames stay the rendered ones (videos show the scene); a server
    that wants no camera gets none, and nothing is read from the cameras for it."""
    frames = simulator.camera_frames(env, obs) if cameras else {}
    request: dict[str, Any] = {}
    for camera in cameras:
        frame = frames[camera]
        request[f"observation/images/{camera}"] = np.full_like(frame.rgb, MID_GREY) if camera in withhold else frame.rgb
        request[f"observation/intrinsics/{camera}"] = frame.K
        request[f"observation/extrinsics/{camera}"] = frame.c2w
    request["observation/state"] = simulator.robot_state(obs)
    request["prompt"] = prompt
    return request, frames

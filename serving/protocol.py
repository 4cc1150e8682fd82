"""The policy protocol's messages: the metadata frame, the observation keys of a request, and their
checks. openpi's websocket protocol carries them (serving/server.py, serving/client.py).

A request is a msgpack map (numpy arrays as openpi_client.msgpack_numpy encodes them), with, for
every camera named in the metadata:

    observation/images/<camera>       uint8 (H, W, 3): the upright pinhole image, any resolution
    observation/intrinsics/<camera>   float (3, 3): K of that image, pixel centres at +0.5
                                      (a centred camera of width W has cx = W / 2)
    observation/extrinsics/<camera>   float (4, 4): camera-to-world, OpenCV axes (x right, y down,
                                      z forward), metres in the robot's world frame

and `observation/state` float (state_dim,) as the training dataset recorded it, `prompt` str (the
task). Optional: `noise_seed` int in [0, 2**63): the policy's initial noise is drawn from it, so the
same request gets the same actions whatever else is batched with it. Other keys are ignored (openpi
clients send extra ones). The server converts the images to the policy's trained convention itself
(flips, resize, K and pose updates), so a client never needs to know how the training data was stored.

Every check raises `ProtocolError` with one line naming the key and the problem. Float inputs are
checked as the policy computes them (float32: a state of 1e300 is inf there), K also against its
image (focal lengths of a real lens, the principal point inside), c2w as a proper rigid motion.
Replies are checked too (`check_actions`): a non-finite action is an error, never an answer.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cache_schemas.camera import check_intrinsics, check_pose
from cache_schemas.errors import G3VLAError
from cache_schemas.observation import PRIVILEGED_PREFIX, Observation

PROTOCOL_VERSION = 1
IMAGE_KEY = "observation/images/{camera}"
INTRINSICS_KEY = "observation/intrinsics/{camera}"
EXTRINSICS_KEY = "observation/extrinsics/{camera}"
STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"
NOISE_SEED_KEY = "noise_seed"
REQUIRED_METADATA = ("cameras", "state_dim", "action_dim", "action_horizon")
MODEL_DTYPE = np.float32  # what the policies compute in: float inputs are checked after this cast
# Keepalive, the same on both ends. The protocol is request/reply, and a peer may go quiet for a
# long while between two messages: a client building or resetting a simulator, starved of CPU by
# other work, or frozen (SIGSTOP, a debugger); a server running a long batch. websockets' default
# (close with 1011 when a ping's pong is 20 s late) ends such a connection, and with it a many-hour
# evaluation. Pings still go out, keeping idle connections open through proxies, but a late pong
# closes nothing: a peer that dies closes its socket, which the other end sees at once, and a
# server that hangs is caught by the client's reply timeout.
PING_INTERVAL_S = 20.0
PING_TIMEOUT_S = None


class ProtocolError(G3VLAError):
    """A request, or a policy's metadata, that does not follow the protocol."""


class PolicyOutputError(G3VLAError):
    """What the policy computed for a request cannot be sent (non-finite actions)."""


def observation_keys(cameras: list[str], state_dim: int) -> dict[str, str]:
    """Every key a request carries, with what it must hold (sent in the metadata frame)."""
    keys = {}
    for cam in cameras:
        keys[IMAGE_KEY.format(camera=cam)] = "uint8 (H, W, 3): upright pinhole image, any size"
        keys[INTRINSICS_KEY.format(camera=cam)] = "float (3, 3): K of that image, pixel centres at +0.5"
        keys[EXTRINSICS_KEY.format(camera=cam)] = "float (4, 4): camera-to-world, OpenCV axes"
    keys[STATE_KEY] = f"float ({state_dim},): robot state as recorded in the training dataset"
    keys[PROMPT_KEY] = "str: the task"
    keys[NOISE_SEED_KEY] = "optional int in [0, 2**63): reproducible actions"
    return keys


def wire_metadata(policy_metadata: dict[str, Any]) -> dict[str, Any]:
    """The metadata frame: the policy's own metadata plus the protocol's version and keys."""
    missing = [k for k in REQUIRED_METADATA if k not in policy_metadata]
    if missing:
        raise ProtocolError(f"the policy's metadata lacks {', '.join(missing)}, which the protocol needs")
    cameras = list(policy_metadata["cameras"])
    return {
        **policy_metadata,
        "protocol_version": PROTOCOL_VERSION,
        "observation_keys": observation_keys(cameras, int(policy_metadata["state_dim"])),
    }


def encode_observation(obs: Observation, noise_seed: int | None = None) -> dict[str, Any]:
    """The request map of an observation (what a client sends)."""
    msg: dict[str, Any] = {}
    for cam, image in obs.images.items():
        msg[IMAGE_KEY.format(camera=cam)] = np.ascontiguousarray(image)
        msg[INTRINSICS_KEY.format(camera=cam)] = np.asarray(obs.intrinsics[cam])
        msg[EXTRINSICS_KEY.format(camera=cam)] = np.asarray(obs.extrinsics[cam])
    msg[STATE_KEY] = np.asarray(obs.state)
    msg[PROMPT_KEY] = obs.prompt
    if noise_seed is not None:
        msg[NOISE_SEED_KEY] = int(noise_seed)
    return msg


def decode_request(message: Any, cameras: list[str], state_dim: int) -> tuple[Observation, int | None]:
    """The observation (and noise seed) of a decoded request; ProtocolError for anything else."""
    if not isinstance(message, dict):
        raise ProtocolError(f"a request must be a msgpack map, got {type(message).__name__}")
    images, intrinsics, extrinsics = {}, {}, {}
    for cam in cameras:
        images[cam] = _image(message, IMAGE_KEY.format(camera=cam), cameras)
        size = images[cam].shape[:2]
        intrinsics[cam] = _matrix(
            message, INTRINSICS_KEY.format(camera=cam), (3, 3), lambda K, key, size=size: check_intrinsics(K, key, size)
        )
        extrinsics[cam] = _matrix(message, EXTRINSICS_KEY.format(camera=cam), (4, 4), check_pose)
    state = _float_array(message, STATE_KEY, (state_dim,))
    prompt = message.get(PROMPT_KEY)
    if not isinstance(prompt, str):
        raise ProtocolError(f"{PROMPT_KEY} must be a str, got {'nothing' if prompt is None else type(prompt).__name__}")
    privileged = {k: v for k, v in message.items() if isinstance(k, str) and k.startswith(PRIVILEGED_PREFIX)}
    return Observation(
        images=images, intrinsics=intrinsics, extrinsics=extrinsics, state=state, prompt=prompt, privileged=privileged
    ), _noise_seed(message)


def _required(message: dict, key: str, cameras: list[str] | None = None) -> Any:
    if key not in message:
        hint = f" (the policy's cameras: {', '.join(cameras)})" if cameras else ""
        raise ProtocolError(f"the request lacks {key}{hint}")
    return message[key]


def _image(message: dict, key: str, cameras: list[str]) -> np.ndarray:
    image = _required(message, key, cameras)
    if not isinstance(image, np.ndarray):
        raise ProtocolError(f"{key} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ProtocolError(f"{key} must be uint8, got {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
        raise ProtocolError(f"{key} must have shape (H, W, 3), got {image.shape}")
    return image


def _float_array(message: dict, key: str, shape: tuple[int, ...]) -> np.ndarray:
    value = _required(message, key)
    if not isinstance(value, np.ndarray):
        raise ProtocolError(f"{key} must be a numpy array, got {type(value).__name__}")
    if value.dtype.kind != "f":
        raise ProtocolError(f"{key} must be a float array, got {value.dtype}")
    if value.shape != shape:
        raise ProtocolError(f"{key} must have shape {shape}, got {value.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        as_computed = value.astype(MODEL_DTYPE)  # checked as the policy will see it: 1e300 is inf in float32
    if not np.all(np.isfinite(as_computed)):
        raise ProtocolError(f"{key} holds values that are not finite in {np.dtype(MODEL_DTYPE).name}, the policy's dtype")
    return as_computed


def _matrix(message: dict, key: str, shape: tuple[int, int], check) -> np.ndarray:
    value = _float_array(message, key, shape)
    try:
        check(value, key)
    except ValueError as exc:
        raise ProtocolError(str(exc)) from None
    return value


def check_actions(reply: Any) -> None:
    """A policy's reply before it is sent: a map whose "actions" are a finite numeric array. A
    non-finite action is never sent to a robot: PolicyOutputError, the request's error frame."""
    actions = reply.get("actions") if isinstance(reply, dict) else None
    if not isinstance(actions, np.ndarray) or actions.dtype.kind not in "fiu":
        raise PolicyOutputError(f"the policy's reply has no numeric actions array (got {type(actions).__name__}); nothing sent")
    bad = int(actions.size - np.count_nonzero(np.isfinite(actions)))
    if bad:
        raise PolicyOutputError(
            f"the policy produced non-finite actions ({bad} of {actions.size} values NaN or infinite) for this observation; nothing sent"
        )


def _noise_seed(message: dict) -> int | None:
    seed = message.get(NOISE_SEED_KEY)
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= int(seed) < 2**63:
        raise ProtocolError(f"{NOISE_SEED_KEY} must be an int in [0, 2**63), got {seed!r}"[:200])
    return int(seed)

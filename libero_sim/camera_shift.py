"""Moving LIBERO's agentview camera: shift levels, a seeded pose drawn around the scene's own camera,
and that pose put into the simulator before an episode's first frame.

A shift is a band per dimension, [min, max] of the change's size, with a random sign (a random
direction for the look-at offset). Bands rather than ranges around zero, so a held-out level can
lie wholly outside the training one. The dimensions, about the scene's nominal camera:

- azimuth and elevation of the camera about its look-at point: where the nominal optical axis meets
  the work surface (the height of the robot's base, which LIBERO mounts on the surface it works on);
- distance to that point, as a fraction of the nominal one;
- roll about the optical axis;
- the look-at point moved on the surface;
- the vertical field of view, in degrees.

A draw is UNIT_DRAWS unit numbers from a seed (`draw`) mapped into a shift's bands (`CameraShift.change`),
so the same trial at two levels moves the camera the same way, further at the larger level. The pose
goes into MuJoCo's model (cam_pos, cam_quat, cam_fovy) after the reset and before the settle steps
that render the first frame. A hard reset rebuilds the model from its XML, so the nominal camera is
there to start from; a soft reset keeps the model, so the nominal camera, remembered the first time
an env's camera is moved, is written back first. Whoever reads the frames reads K and camera-to-world from the simulator as
always (`simulator.camera_frames`), never from the sampled numbers.
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import numpy as np
from pydantic import Field

from cache_schemas.errors import G3VLAError, read_json_file
from cache_schemas.validation import parse, schema
from libero_sim.seed_streams import stream

if TYPE_CHECKING:
    from libero.libero.envs import OffScreenRenderEnv
    from libero.libero.envs.env_wrapper import ControlEnv

CAMERA = "agentview"  # the moved camera; the wrist camera stays rigid on the hand
MIN_HEIGHT_M = 0.05  # the lowest camera height above the work surface a shift may reach
MAX_ELEVATION_DEG = 85.0  # above this the camera passes over the look-at point and the view flips

Band = Annotated[tuple[float, float], Field()]  # [min, max] size of a change, 0 <= min <= max


@schema
@dataclass(frozen=True)
class CameraShift:
    """The bands of a camera shift (each [min, max] of the change's size; the sign is drawn)."""

    azimuth_deg: Band = (0.0, 0.0)
    elevation_deg: Band = (0.0, 0.0)
    distance_fraction: Band = (0.0, 0.0)  # 0.1: 10% nearer or farther
    roll_deg: Band = (0.0, 0.0)
    lookat_offset_m: Band = (0.0, 0.0)
    fovy_deg: Band = (0.0, 0.0)

    def bands(self) -> dict[str, tuple[float, float]]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @property
    def moves(self) -> bool:
        return any(hi > 0 for _, hi in self.bands().values())

    def change(self, unit: np.ndarray) -> CameraChange:
        """The change UNIT_DRAWS numbers in [-1, 1] pick from the bands (one of them the offset's direction)."""

        def signed(band: tuple[float, float], u: float) -> float:
            lo, hi = band
            return math.copysign(lo + (hi - lo) * abs(u), u)

        return CameraChange(
            azimuth_deg=signed(self.azimuth_deg, unit[0]),
            elevation_deg=signed(self.elevation_deg, unit[1]),
            distance_fraction=signed(self.distance_fraction, unit[2]),
            roll_deg=signed(self.roll_deg, unit[3]),
            lookat_offset_m=abs(signed(self.lookat_offset_m, unit[4])),
            lookat_direction_deg=180.0 * float(unit[5]),
            fovy_deg=signed(self.fovy_deg, unit[6]),
        )


@dataclass(frozen=True)
class CameraChange:
    """One drawn change of the camera, in the shift's dimensions."""

    azimuth_deg: float = 0.0
    elevation_deg: float = 0.0
    distance_fraction: float = 0.0
    roll_deg: float = 0.0
    lookat_offset_m: float = 0.0
    lookat_direction_deg: float = 0.0
    fovy_deg: float = 0.0


# The named levels. LIBERO-plus's camera dimension moves one thing at a time, up to 75 degrees of
# azimuth, +15 of elevation, twice the distance and about 10 degrees of look direction (no roll, no
# field of view), with medians of 27-53 degrees of azimuth and 1.3-1.8 times the distance over its
# levels; `large` moves all together, to about its middle levels.
LEVELS: dict[str, CameraShift] = {
    "none": CameraShift(),
    "small": CameraShift(
        azimuth_deg=(0, 10), elevation_deg=(0, 5), distance_fraction=(0, 0.1), roll_deg=(0, 2), lookat_offset_m=(0, 0.03), fovy_deg=(0, 3)
    ),
    "medium": CameraShift(
        azimuth_deg=(0, 25), elevation_deg=(0, 10), distance_fraction=(0, 0.25), roll_deg=(0, 4), lookat_offset_m=(0, 0.06), fovy_deg=(0, 5)
    ),
    "large": CameraShift(
        azimuth_deg=(0, 50), elevation_deg=(0, 15), distance_fraction=(0, 0.4), roll_deg=(0, 6), lookat_offset_m=(0, 0.1), fovy_deg=(0, 8)
    ),
}
UNIT_DRAWS = 7


@dataclass(frozen=True)
class NamedShift:
    """A shift as a run refers to it: a level's name, or a spec file's stem."""

    name: str
    shift: CameraShift = field(default_factory=CameraShift)

    def as_dict(self) -> dict:
        return {"name": self.name, **{k: list(v) for k, v in self.shift.bands().items()}}

    @classmethod
    def from_dict(cls, d: dict) -> NamedShift:
        """The inverse of as_dict (for a shift that was checked when it was written)."""
        return cls(d["name"], CameraShift(**{k: tuple(v) for k, v in d.items() if k != "name"}))


def resolve_shift(text: str, where: str) -> NamedShift:
    """A level name or a JSON file of bands, checked (`where` names the option in errors)."""
    text = text.strip()
    if text in LEVELS:
        return NamedShift(text, LEVELS[text])
    path = Path(text)
    if path.suffix != ".json" or not path.is_file():
        raise G3VLAError(f"{where} {text!r}: not a level ({', '.join(LEVELS)}) nor a JSON file of bands")
    shift = parse(CameraShift, read_json_file(path, where), str(path))
    if path.stem in LEVELS and shift != LEVELS[path.stem]:
        raise G3VLAError(f"{path}: its name {path.stem!r} is a level's, with other bands; rename the file")
    return NamedShift(path.stem, check_bands(shift, str(path)))


def resolve_shifts(text: str, where: str) -> list[NamedShift]:
    """Comma-separated levels or spec files, each once."""
    shifts = [resolve_shift(t, where) for t in text.split(",") if t.strip()]
    if not shifts:
        raise G3VLAError(f"{where} names no camera shift")
    names = [s.name for s in shifts]
    if len(set(names)) != len(names):
        raise G3VLAError(f"{where} {text!r} names a camera shift twice")
    return shifts


def check_bands(shift: CameraShift, where: str) -> CameraShift:
    """What a shift must be on any scene: bands [min, max] with 0 <= min <= max, turns of at most
    180 degrees, and a distance that never reaches the look-at point."""
    for name, (lo, hi) in shift.bands().items():
        if not 0 <= lo <= hi:
            raise G3VLAError(f"{where}: {name}: a band is [min, max] with 0 <= min <= max (got [{lo}, {hi}])")
    for name in ("azimuth_deg", "roll_deg"):  # a turn by more than 180 degrees either way is a smaller turn the other way
        if getattr(shift, name)[1] > 180:
            raise G3VLAError(f"{where}: {name}: at most 180 degrees either way (got {getattr(shift, name)[1]})")
    if shift.distance_fraction[1] >= 1:
        raise G3VLAError(f"{where}: distance_fraction: below 1, or the camera reaches its look-at point (got {shift.distance_fraction[1]})")
    if shift.fovy_deg[1] >= 180:
        raise G3VLAError(f"{where}: fovy_deg: the field of view stays inside (0, 180) degrees (got a change of {shift.fovy_deg[1]})")
    return shift


def draw(seed: int, *parts: str | int) -> np.ndarray:
    """UNIT_DRAWS numbers in [-1, 1] from (seed, parts...): the same trial draws the same numbers at
    every level and in every process."""
    return np.random.default_rng(stream(seed, *parts, "camera")).uniform(-1.0, 1.0, UNIT_DRAWS)


@dataclass(frozen=True)
class CameraPose:
    """A camera in the world: MuJoCo's camera frame (x right, y up, looking along -z) and fovy."""

    position: np.ndarray  # (3,)
    rotation: np.ndarray  # (3, 3), columns the camera's axes in world
    fovy_deg: float


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The rotation of a camera at `position` looking at `target` with the world's z up and no roll."""
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return np.stack([right, up, -forward], axis=1)


def surface_point(nominal: CameraPose, surface_z: float) -> np.ndarray:
    """Where the nominal optical axis meets the work surface."""
    forward = -nominal.rotation[:, 2]
    if forward[2] >= -1e-6 or nominal.position[2] <= surface_z:
        raise G3VLAError(f"the {CAMERA} camera does not look down at the work surface (z = {surface_z:.3f} m); it cannot be orbited")
    return nominal.position + (surface_z - nominal.position[2]) / forward[2] * forward


def moved(nominal: CameraPose, surface_z: float, change: CameraChange) -> CameraPose:
    """The nominal camera moved by `change` about its look-at point on the surface. A change of zero
    is the nominal camera (its roll about the look-at frame, if any, is kept)."""
    target = surface_point(nominal, surface_z)
    offset = nominal.position - target
    distance = float(np.linalg.norm(offset))
    azimuth = math.atan2(offset[1], offset[0]) + math.radians(change.azimuth_deg)
    elevation = math.asin(offset[2] / distance) + math.radians(change.elevation_deg)
    direction = math.radians(change.lookat_direction_deg)
    target = target + change.lookat_offset_m * np.array([math.cos(direction), math.sin(direction), 0.0])
    distance *= 1.0 + change.distance_fraction
    position = target + distance * np.array(
        [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
    )
    residual = look_at(nominal.position, surface_point(nominal, surface_z)).T @ nominal.rotation
    c, s = math.cos(math.radians(change.roll_deg)), math.sin(math.radians(change.roll_deg))
    roll = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return CameraPose(position, look_at(position, target) @ roll @ residual, nominal.fovy_deg + change.fovy_deg)


def _camera_id(env: OffScreenRenderEnv | ControlEnv) -> int:
    model = env.sim.model
    cam = model.camera_name2id(CAMERA)
    if model.cam_bodyid[cam] != 0 or model.cam_mode[cam] != 0:
        raise G3VLAError(f"the {CAMERA} camera is not fixed in the world in this scene; it cannot be moved")
    return cam


def nominal_pose(env: OffScreenRenderEnv | ControlEnv) -> CameraPose:
    """The scene's camera as its model holds it (right after a reset, the XML's)."""
    import mujoco

    model = env.sim.model
    cam = _camera_id(env)
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, np.asarray(model.cam_quat[cam], dtype=np.float64))
    return CameraPose(np.array(model.cam_pos[cam], dtype=np.float64), rotation.reshape(3, 3), float(model.cam_fovy[cam]))


def surface_height(env: OffScreenRenderEnv | ControlEnv) -> float:
    """The work surface's height: the robot base's (LIBERO mounts the arm on the surface it works on)."""
    env.sim.forward()
    return float(env.sim.data.body_xpos[env.sim.model.body_name2id(env.env.robots[0].robot_model.root_body)][2])


def place_camera(env: OffScreenRenderEnv, pose: CameraPose) -> None:
    """Put the camera at `pose` in the model and bring the simulator's derived poses up to date."""
    import mujoco

    model = env.sim.model
    cam = _camera_id(env)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(pose.rotation).reshape(9))
    model.cam_pos[cam] = pose.position
    model.cam_quat[cam] = quat
    model.cam_fovy[cam] = pose.fovy_deg
    env.sim.forward()


# env -> its camera's nominal (cam_pos, cam_quat, cam_fovy), the XML's values, taken before its first move.
_NOMINAL: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _restore_nominal(env: OffScreenRenderEnv) -> None:
    """Write back the nominal camera an earlier episode moved away from (a soft reset keeps the
    model); the exact values read before the first move, so an unshifted episode after a shifted one
    renders what it would have on a fresh env."""
    if env not in _NOMINAL:
        return
    cam, model = _camera_id(env), env.sim.model
    model.cam_pos[cam], model.cam_quat[cam], model.cam_fovy[cam] = (v.copy() for v in _NOMINAL[env])
    env.sim.forward()


@dataclass(frozen=True)
class CameraMove:
    """What moves an episode's camera: a shift and the episode's draw (`draw`)."""

    shift: CameraShift
    unit: np.ndarray

    def apply(self, env: OffScreenRenderEnv) -> None:
        """Move the camera of a freshly reset env, from the nominal pose; a shift that moves nothing
        leaves the nominal camera in place (so `none` is exactly today's observation)."""
        _restore_nominal(env)
        if not self.shift.moves:
            return
        cam, model = _camera_id(env), env.sim.model
        _NOMINAL.setdefault(env, (model.cam_pos[cam].copy(), model.cam_quat[cam].copy(), model.cam_fovy[cam].copy()))
        place_camera(env, moved(nominal_pose(env), surface_height(env), self.shift.change(self.unit)))


def camera_record(env: OffScreenRenderEnv) -> dict:
    """The moved camera as the simulator holds it now: camera-to-world (OpenCV axes, row-major) and fovy."""
    from robosuite.utils.camera_utils import get_camera_extrinsic_matrix

    cam = env.sim.model.camera_name2id(CAMERA)
    c2w = np.asarray(get_camera_extrinsic_matrix(env.sim, CAMERA), dtype=np.float64)
    return {"c2w": [round(float(x), 6) for x in c2w.reshape(16)], "fovy": round(float(env.sim.model.cam_fovy[cam]), 6)}


def check_on_scenes(named: NamedShift, tasks: list[tuple[str, int]], where: str) -> None:
    """The shift's extremes on each task's scene: the camera stays above the work surface and below
    the top, and its field of view inside (0, 180) degrees. One error line naming the task otherwise."""
    from libero_sim import simulator

    shift = named.shift
    if not shift.moves:
        return
    seen: set[str] = set()
    for suite, task_id in tasks:
        scene = simulator.scene_class(suite, task_id)
        if scene in seen:
            continue
        seen.add(scene)
        env = simulator.make_model_env(suite, task_id)
        try:
            nominal, surface = nominal_pose(env), surface_height(env)
        finally:
            env.close()
        target = surface_point(nominal, surface)
        offset = nominal.position - target
        distance = float(np.linalg.norm(offset))
        elevation = math.degrees(math.asin(offset[2] / distance))
        lowest = distance * (1 - shift.distance_fraction[1]) * math.sin(math.radians(elevation - shift.elevation_deg[1]))
        label = f"{where}: {named.name} on {suite}:{task_id}"
        if lowest < MIN_HEIGHT_M:
            raise G3VLAError(
                f"{label}: elevation {elevation:.1f} - {shift.elevation_deg[1]} deg "
                f"at {1 - shift.distance_fraction[1]:.2f} of the distance "
                f"puts the camera {lowest:.3f} m above the work surface (at least {MIN_HEIGHT_M} m): under the table"
            )
        if elevation + shift.elevation_deg[1] > MAX_ELEVATION_DEG:
            raise G3VLAError(
                f"{label}: elevation {elevation:.1f} + {shift.elevation_deg[1]} deg passes {MAX_ELEVATION_DEG} deg, "
                "over the top of the look-at point"
            )
        low, high = nominal.fovy_deg - shift.fovy_deg[1], nominal.fovy_deg + shift.fovy_deg[1]
        if not (0 < low and high < 180):
            raise G3VLAError(f"{label}: fovy {nominal.fovy_deg:g} +- {shift.fovy_deg[1]} deg leaves (0, 180) degrees")

"""Hand-eye calibration: the pose of a camera rigidly mounted on a robot's end effector, per frame,
from the end-effector pose the dataset records in its state.

    c2w = T_world_ee(state) . ee_from_camera

T_world_ee has its origin at `state[position]` (metres, world frame) and its rotation from
`state[axis_angle]`, a rotation vector r = angle * unit axis (radians) with R_world_ee = exp([r]x)
(Rodrigues; the end-effector frame's axes expressed in the world frame). This is what robosuite's
`quat2axisangle` returns for an xyzw quaternion, and what the LIBERO datasets store in state[3:6].
`ee_from_camera` is fixed (OpenCV camera axes), e.g. from the robot model or a hand-eye calibration
of a real arm; K is fixed and given for an image of `image_size`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cache_schemas.camera import scale_intrinsics
from cache_schemas.errors import DatasetError

ROTATION_CONVENTION = "axis_angle: r = angle * axis (radians), R_world_ee = exp([r]x), i.e. robosuite quat2axisangle of an xyzw quaternion"


@dataclass(frozen=True)
class HandEye:
    state_key: str  # per-frame feature holding the end-effector pose
    position: tuple[int, int]  # [start, stop) of the end-effector position in the state
    axis_angle: tuple[int, int]  # [start, stop) of the end-effector rotation vector in the state
    K: tuple[tuple[float, ...], ...]  # 3x3, pixel centres at +0.5, for an image of image_size
    ee_from_camera: tuple[tuple[float, ...], ...]  # 4x4, OpenCV camera axes
    image_size: tuple[int, int]  # (height, width) that K is for
    table: str | None = None  # where the constants came from (a calibration table's name)
    table_sha256: str | None = None

    def __post_init__(self) -> None:
        for name in ("position", "axis_angle"):
            start, stop = getattr(self, name)
            if not 0 <= start < stop or stop - start != 3:
                raise DatasetError(f"hand-eye '{name}' slice [{start}, {stop}) must name 3 state entries")

    @property
    def state_dim_needed(self) -> int:
        return max(self.position[1], self.axis_angle[1])

    def c2w(self, state: np.ndarray) -> np.ndarray:
        """(n, 4, 4) camera-to-world of the camera for (n, d) states."""
        from scipy.spatial.transform import Rotation

        state = np.asarray(state, dtype=np.float64)
        if state.ndim != 2 or state.shape[1] < self.state_dim_needed:
            raise DatasetError(
                f"'{self.state_key}' has {state.shape[-1] if state.ndim else 0} entries per frame, but the hand-eye "
                f"calibration reads entries up to {self.state_dim_needed} "
                f"(position {list(self.position)}, axis-angle {list(self.axis_angle)})"
            )
        if not np.all(np.isfinite(state[:, : self.state_dim_needed])):
            raise DatasetError(f"'{self.state_key}' holds non-finite end-effector poses")
        world_ee = np.tile(np.eye(4), (len(state), 1, 1))
        world_ee[:, :3, :3] = Rotation.from_rotvec(state[:, slice(*self.axis_angle)]).as_matrix()
        world_ee[:, :3, 3] = state[:, slice(*self.position)]
        return world_ee @ np.asarray(self.ee_from_camera, dtype=np.float64)

    def intrinsics(self, height: int, width: int) -> np.ndarray:
        """(3, 3) K for frames of (height, width), scaled from `image_size` (exact with +0.5 pixel centres)."""
        return scale_intrinsics(np.asarray(self.K, dtype=np.float64), width / self.image_size[1], height / self.image_size[0])

    def as_attrs(self) -> dict:
        return {
            "state_key": self.state_key,
            "position": list(self.position),
            "axis_angle": list(self.axis_angle),
            "rotation_convention": ROTATION_CONVENTION,
            "K": [list(r) for r in self.K],
            "ee_from_camera": [list(r) for r in self.ee_from_camera],
            "image_size": list(self.image_size),
            "table": self.table,
            "table_sha256": self.table_sha256,
        }

"""Dataset profiles: which features of a LeRobot dataset are which camera, how its stored frames
relate to the pinhole view, and where calibration comes from. Profiles are data (JSON files or the
built-in conventions below), never guesses: a requested camera without calibration is an error.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cache_schemas.camera import ImageTransform, check_intrinsics, check_pose, gl_to_cv_pose, integer_centre_to_half
from cache_schemas.errors import DatasetError

# Feature-key layout written by the LIBERO recorder (libero_sim/recorder.py).
RECORDER_RGB_KEY = "observation.images.{camera}"
RECORDER_DEPTH_KEY = "observation.depth.{camera}"
RECORDER_INTRINSICS_KEY = "observation.calib.{camera}.intrinsics"
RECORDER_EXTRINSICS_KEY = "observation.calib.{camera}.extrinsics"


@dataclass(frozen=True)
class CameraProfile:
    """One camera of a dataset.

    Calibration is either per-frame features (flat row-major (9,) K and (16,) camera-to-world) or
    fixed values given by the user. Either way it describes the upright pinhole camera; the stored
    frames are that view transformed by `stored_from_pinhole`.
    """

    name: str
    rgb_key: str
    stored_from_pinhole: str = "none"
    depth_key: str | None = None
    intrinsics_key: str | None = None
    extrinsics_key: str | None = None
    fixed_K: list[list[float]] | None = None
    fixed_c2w: list[list[float]] | None = None
    # 0.5 when K already uses the contract's pixel centres (MuJoCo, robosuite); 0.0 for OpenCV's
    # integer-centre convention, which gets +0.5 on cx and cy when read.
    pixel_centre: float = 0.5
    pose_axes: str = "opencv"  # or "opengl": converted with c2w . diag(1, -1, -1, 1)

    @property
    def transform(self) -> ImageTransform:
        return ImageTransform.parse(self.stored_from_pinhole)

    def calibration_keys(self) -> list[str]:
        return [k for k in (self.intrinsics_key, self.extrinsics_key) if k is not None]

    def check_complete(self, features: dict[str, Any]) -> None:
        """Raise DatasetError unless every key this camera names exists and calibration is given."""
        for key in (self.rgb_key, self.depth_key, self.intrinsics_key, self.extrinsics_key):
            if key is not None and key not in features:
                raise DatasetError(f"camera '{self.name}': feature '{key}' is not in the dataset")
        if self.intrinsics_key is None and self.fixed_K is None:
            raise DatasetError(f"camera '{self.name}' has no intrinsics (neither a per-frame feature nor fixed values)")
        if self.extrinsics_key is None and self.fixed_c2w is None:
            raise DatasetError(f"camera '{self.name}' has no camera pose (neither a per-frame feature nor fixed values)")
        try:
            self.transform  # noqa: B018 -- parsing is the check
        except ValueError as exc:
            raise DatasetError(f"camera '{self.name}': {exc}") from None

    def to_pinhole_calibration(self, K_raw: np.ndarray, c2w_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bring (n, 3, 3) K and (n, 4, 4) c2w as stored by the source into the contract's
        pixel-centre and OpenCV-axes conventions, and check them."""
        K = integer_centre_to_half(K_raw) if self.pixel_centre == 0.0 else np.asarray(K_raw, dtype=np.float64)
        c2w = gl_to_cv_pose(c2w_raw) if self.pose_axes == "opengl" else np.asarray(c2w_raw, dtype=np.float64)
        try:
            check_intrinsics(K, f"camera '{self.name}'")
            check_pose(c2w, f"camera '{self.name}'")
        except ValueError as exc:
            raise DatasetError(str(exc)) from None
        return K, c2w


@dataclass(frozen=True)
class DatasetProfile:
    name: str
    cameras: tuple[CameraProfile, ...] = field(default_factory=tuple)

    def select(self, names: list[str] | None) -> DatasetProfile:
        if not names:
            return self
        known = {c.name: c for c in self.cameras}
        missing = [n for n in names if n not in known]
        if missing:
            raise DatasetError(f"camera(s) {', '.join(missing)} not in profile '{self.name}' (has {', '.join(known)})")
        return DatasetProfile(self.name, tuple(known[n] for n in names))

    def as_attrs(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> DatasetProfile:
        """The profile a cache was built with, from its attributes (`dataset.profile`)."""
        return cls(name=attrs["name"], cameras=tuple(CameraProfile(**c) for c in attrs["cameras"]))

    def camera(self, name: str) -> CameraProfile:
        return next(c for c in self.cameras if c.name == name)


def load_profile(path: Path) -> DatasetProfile:
    """A profile from a JSON file: {"name": ..., "cameras": [{"name": ..., "rgb_key": ..., ...}]}."""
    try:
        data = json.loads(Path(path).read_text())
        cameras = tuple(CameraProfile(**c) for c in data["cameras"])
        return DatasetProfile(name=data.get("name", Path(path).stem), cameras=cameras)
    except FileNotFoundError:
        raise DatasetError(f"profile file {path} does not exist") from None
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise DatasetError(f"profile file {path} is malformed: {exc}") from None


def recorder_profile(features: dict[str, Any]) -> DatasetProfile | None:
    """The profile of a dataset in the recorder's layout (per-frame calibration features beside each
    camera), or None when the dataset does not follow it."""
    prefix = RECORDER_RGB_KEY.format(camera="")
    cameras = []
    for key in features:
        if not key.startswith(prefix):
            continue
        cam = key[len(prefix):]
        intr, extr = RECORDER_INTRINSICS_KEY.format(camera=cam), RECORDER_EXTRINSICS_KEY.format(camera=cam)
        if intr not in features or extr not in features:
            continue
        depth = RECORDER_DEPTH_KEY.format(camera=cam)
        cameras.append(
            CameraProfile(
                name=cam,
                rgb_key=key,
                depth_key=depth if depth in features else None,
                intrinsics_key=intr,
                extrinsics_key=extr,
            )
        )
    return DatasetProfile(name="g3vla_recorder", cameras=tuple(cameras)) if cameras else None

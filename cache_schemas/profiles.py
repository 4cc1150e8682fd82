"""Dataset profiles: which features of a LeRobot dataset are which camera, how its stored frames
relate to the pinhole view, and where calibration comes from. Profiles are data (JSON files, the
built-in profiles shipped in builtin_profiles/, or the recorder's layout below), never guesses: a
requested camera without calibration is an error.

A profile file: {"name", "version", "description", "cameras": [camera, ...]}. A camera names its
`rgb_key`, its `stored_from_pinhole` transform (none, flip_x, flip_y, rot180) and one calibration
source:
- per-frame features: `intrinsics_key` (flat (9,) K) and `extrinsics_key` (flat (16,) c2w);
- fixed values: `fixed_K`, `fixed_c2w`;
- fixed per task: `per_task` {"table", "camera", "suites"} (task_calibration.py);
- hand-eye: `hand_eye` {"table", "camera", "state_key", "position", "axis_angle"} (hand_eye.py).
A per-task or hand-eye source takes its numbers from a calibration table: `table` names a built-in
table (builtin_profiles/tables/NAME.json) or a JSON file relative to the profile file, and `camera`
picks the table's section. Instead of a table, the numbers may be given inline (per_task: "tasks"
and "image_size"; hand_eye: "K", "ee_from_camera", "image_size").
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field

from cache_schemas.camera import ImageTransform, check_intrinsics, check_pose, gl_to_cv_pose, integer_centre_to_half
from cache_schemas.errors import DatasetError, G3VLAError
from cache_schemas.hand_eye import HandEye
from cache_schemas.task_calibration import PerTask, TaskCamera
from cache_schemas.validation import NonNegative, parse, schema

# Feature-key layout written by the LIBERO recorder and replay (libero_sim/dataset_layout.py).
RECORDER_RGB_KEY = "observation.images.{camera}"
RECORDER_DEPTH_KEY = "observation.depth.{camera}"
RECORDER_INTRINSICS_KEY = "observation.calib.{camera}.intrinsics"
RECORDER_EXTRINSICS_KEY = "observation.calib.{camera}.extrinsics"
# LeRobot's names of the robot state and the action, which the recorder writes and training reads.
STATE_KEY = "observation.state"
ACTION_KEY = "action"
# The per-frame column that names a row's task (its instruction is in meta/tasks.parquet).
TASK_INDEX_KEY = "task_index"
BUILTIN_FOLDER = "builtin_profiles"


@schema
@dataclass(frozen=True)
class CameraProfile:
    """One camera of a dataset.

    Calibration is per-frame features (flat row-major (9,) K and (16,) camera-to-world), fixed
    values, fixed per task, or hand-eye (see the module docstring). Whichever it is, it describes
    the upright pinhole camera; the stored frames are that view transformed by `stored_from_pinhole`.
    """

    name: str
    rgb_key: str
    stored_from_pinhole: Literal["none", "flip_x", "flip_y", "rot180"] = "none"  # ImageTransform's names
    depth_key: str | None = None
    intrinsics_key: str | None = None
    extrinsics_key: str | None = None
    fixed_K: list[list[float]] | None = None
    fixed_c2w: list[list[float]] | None = None
    # 0.5 when K already uses the contract's pixel centres (MuJoCo, robosuite); 0.0 for OpenCV's
    # integer-centre convention, which gets +0.5 on cx and cy when read.
    pixel_centre: Literal[0.5, 0.0] = 0.5
    pose_axes: Literal["opencv", "opengl"] = "opencv"  # opengl: converted with c2w . diag(1, -1, -1, 1)
    per_task: PerTask | None = None
    hand_eye: HandEye | None = None

    @property
    def transform(self) -> ImageTransform:
        return ImageTransform.parse(self.stored_from_pinhole)

    def calibration_keys(self) -> list[str]:
        """The per-frame columns the calibration is computed from."""
        if self.hand_eye is not None:
            return [self.hand_eye.state_key]
        if self.per_task is not None:
            return [TASK_INDEX_KEY]
        return [k for k in (self.intrinsics_key, self.extrinsics_key) if k is not None]

    def check_complete(self, features: dict[str, Any]) -> None:
        """Raise DatasetError unless every key this camera names exists and calibration is given."""
        for key in (self.rgb_key, self.depth_key, self.intrinsics_key, self.extrinsics_key, self.hand_eye and self.hand_eye.state_key):
            if key is not None and key not in features:
                raise DatasetError(f"camera '{self.name}': feature '{key}' is not in the dataset")
        sources = [k for k in ("per_task", "hand_eye") if getattr(self, k) is not None]
        own = [k for k in ("intrinsics_key", "extrinsics_key", "fixed_K", "fixed_c2w") if getattr(self, k) is not None]
        twice = [pair for pair in (("intrinsics_key", "fixed_K"), ("extrinsics_key", "fixed_c2w")) if set(pair) <= set(own)]
        if len(sources) + bool(own) > 1 or twice:
            given = ", ".join(sources + own)
            raise DatasetError(
                f"camera '{self.name}' has more than one calibration source ({given}); give one of: per-frame "
                f"features, fixed values, per_task, hand_eye (and for K and the pose, a feature or a fixed value, not both)"
            )
        if self.depth_key is not None and not (features[self.depth_key].get("info") or {}).get("is_depth_map"):
            raise DatasetError(
                f"camera '{self.name}': depth_key '{self.depth_key}' is not a depth map (LeRobot's info.is_depth_map is not true)"
            )
        if self.hand_eye is not None:
            dim = int(np.prod(features[self.hand_eye.state_key].get("shape") or (0,)))
            if dim < self.hand_eye.state_dim_needed:
                raise DatasetError(
                    f"camera '{self.name}': '{self.hand_eye.state_key}' has {dim} entries, but the hand-eye calibration reads "
                    f"position {list(self.hand_eye.position)} and axis-angle {list(self.hand_eye.axis_angle)} "
                    f"(needs {self.hand_eye.state_dim_needed})"
                )
        if self.hand_eye is None and self.per_task is None:
            if self.intrinsics_key is None and self.fixed_K is None:
                raise DatasetError(f"camera '{self.name}' has no intrinsics (neither a per-frame feature nor fixed values)")
            if self.extrinsics_key is None and self.fixed_c2w is None:
                raise DatasetError(f"camera '{self.name}' has no camera pose (neither a per-frame feature nor fixed values)")

    def to_pinhole_calibration(
        self, K_raw: np.ndarray, c2w_raw: np.ndarray, image_size: tuple[int, int], first_row: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Bring (n, 3, 3) K and (n, 4, 4) c2w of dataset rows first_row.. as stored by the source
        into the contract's pixel-centre and OpenCV-axes conventions, and check them against the
        (height, width) of the image they calibrate."""
        K = integer_centre_to_half(K_raw) if self.pixel_centre == 0.0 else np.asarray(K_raw, dtype=np.float64)
        c2w = gl_to_cv_pose(c2w_raw) if self.pose_axes == "opengl" else np.asarray(c2w_raw, dtype=np.float64)
        try:
            check_intrinsics(K, f"camera '{self.name}'", image_size, first_row)
            check_pose(c2w, f"camera '{self.name}'", first_row=first_row)
        except ValueError as exc:
            raise DatasetError(str(exc)) from None
        return K, c2w

    def as_attrs(self) -> dict[str, Any]:
        """The camera as the cache attributes record it: its calibration's numbers, and its table's name and hash."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("per_task", "hand_eye")}
        out["calibration"] = self.calibration_source
        out["per_task"] = self.per_task.as_attrs() if self.per_task else None
        out["hand_eye"] = self.hand_eye.as_attrs() if self.hand_eye else None
        return out

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> CameraProfile:
        fields = {f.name for f in dataclasses.fields(cls)}
        values = {k: v for k, v in attrs.items() if k in fields}  # "calibration" is derived
        for key, build in (("per_task", _per_task), ("hand_eye", _hand_eye)):
            if values.get(key):
                values[key] = build(values[key], values[key]["table"], values[key]["table_sha256"])
        return cls(**values)

    @property
    def calibration_source(self) -> str:
        if self.hand_eye is not None:
            return "hand_eye"
        if self.per_task is not None:
            return "per_task"
        return "per_frame" if self.intrinsics_key or self.extrinsics_key else "fixed"


@dataclass(frozen=True)
class DatasetProfile:
    name: str
    cameras: tuple[CameraProfile, ...] = field(default_factory=tuple)
    version: int | None = None
    origin: str | None = None  # "builtin", a profile file's path, or the layout it was derived from
    sha256: str | None = None  # of the profile file
    # The features training reads beside the cameras (LeRobot's names unless the dataset's differ).
    state_key: str = STATE_KEY
    action_key: str = ACTION_KEY

    def select(self, names: list[str] | None) -> DatasetProfile:
        if not names:
            return self
        known = {c.name: c for c in self.cameras}
        missing = [n for n in names if n not in known]
        if missing:
            raise DatasetError(f"camera(s) {', '.join(missing)} not in profile '{self.name}' (has {', '.join(known)})")
        return dataclasses.replace(self, cameras=tuple(known[n] for n in names))

    def as_attrs(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "version": self.version,
            "origin": self.origin,
            "sha256": self.sha256,
            "state_key": self.state_key,
            "action_key": self.action_key,
            "cameras": [c.as_attrs() for c in self.cameras],
        }

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> DatasetProfile:
        """The profile a cache was built with, from its attributes (`dataset.profile`)."""
        return cls(
            name=attrs["name"],
            cameras=tuple(CameraProfile.from_attrs(c) for c in attrs["cameras"]),
            version=attrs.get("version"),
            origin=attrs.get("origin"),
            sha256=attrs.get("sha256"),
            state_key=attrs.get("state_key", cls.state_key),
            action_key=attrs.get("action_key", cls.action_key),
        )

    def camera(self, name: str) -> CameraProfile:
        return next(c for c in self.cameras if c.name == name)


def builtin_folder() -> Path:
    return Path(str(resources.files("cache_schemas") / BUILTIN_FOLDER))


def builtin_profile_names() -> list[str]:
    return sorted(p.stem for p in builtin_folder().glob("*.json"))


def builtin_table_path(name: str) -> Path:
    return builtin_folder() / "tables" / f"{name}.json"


def load_profile(name_or_path: str | Path) -> DatasetProfile:
    """A built-in profile by name, or a profile JSON file (see the module docstring)."""
    text = str(name_or_path)
    if text in builtin_profile_names():
        return _parse_profile(builtin_folder() / f"{text}.json", origin="builtin")
    path = Path(name_or_path)
    if not path.is_file():
        raise DatasetError(f"unknown profile {text!r}: not a built-in profile ({', '.join(builtin_profile_names())}) and no such file")
    return _parse_profile(path, origin=str(path.resolve()))


@schema
@dataclass(frozen=True)
class ProfileFile:
    """A profile file as written; each camera is then parsed as a CameraProfile."""

    cameras: Annotated[tuple[dict[str, Any], ...], Field(min_length=1)]
    name: str | None = None
    version: NonNegative | None = None
    description: str = ""
    state_key: str = DatasetProfile.state_key
    action_key: str = DatasetProfile.action_key


def _parse_profile(path: Path, origin: str) -> DatasetProfile:
    raw = path.read_bytes()
    where = f"profile {path}"
    try:
        data = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{where} is not valid JSON: {exc}") from None
    try:
        file = parse(ProfileFile, data, where)
        cameras = tuple(_parse_camera(dict(c), path.parent, f"{where}: cameras[{i}]") for i, c in enumerate(file.cameras))
    except G3VLAError as exc:
        raise DatasetError(str(exc)) from None
    names = [c.name for c in cameras]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise DatasetError(f"{where}: camera name(s) {', '.join(repeated)} given more than once")
    return DatasetProfile(
        name=file.name or path.stem,
        cameras=cameras,
        version=file.version,
        origin=origin,
        sha256=hashlib.sha256(raw).hexdigest(),
        state_key=file.state_key,
        action_key=file.action_key,
    )


def _parse_camera(data: dict[str, Any], folder: Path, where: str) -> CameraProfile:
    """A camera's plain fields through its schema; its per_task or hand_eye spec through its table."""
    per_task, hand_eye = data.pop("per_task", None), data.pop("hand_eye", None)
    camera = parse(CameraProfile, data, where)
    try:
        return dataclasses.replace(
            camera,
            per_task=None if per_task is None else _parse_per_task(dict(per_task), folder),
            hand_eye=None if hand_eye is None else _parse_hand_eye(dict(hand_eye), folder),
        )
    except DatasetError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{where}: malformed per_task or hand_eye calibration: {type(exc).__name__}: {exc}") from None


def _table_section(spec: dict[str, Any], kind: str, folder: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(values, provenance) of a per_task or hand_eye spec: its table's section for `camera`, or the
    spec itself when the numbers are given inline."""
    name = spec.pop("table", None)
    camera = spec.pop("camera", None)
    if name is None:
        return spec, {"table": None, "table_sha256": None}
    path = folder / name if str(name).endswith(".json") else builtin_table_path(name)
    if not path.is_file():
        raise DatasetError(f"calibration table {name!r} not found ({path})")
    raw = path.read_bytes()
    table = json.loads(raw)
    section = table.get(kind, {}).get(camera)
    if section is None:
        raise DatasetError(f"calibration table {name!r} has no {kind} entry for camera {camera!r}")
    values = {"image_size": table["image_size"], **section, **spec}
    return values, {"table": table.get("name", Path(name).stem), "table_sha256": hashlib.sha256(raw).hexdigest()}


def _parse_per_task(spec: dict[str, Any], folder: Path) -> PerTask:
    values, provenance = _table_section(spec, "per_task", folder)
    return _per_task(values, **provenance)


def _parse_hand_eye(spec: dict[str, Any], folder: Path) -> HandEye:
    values, provenance = _table_section(spec, "hand_eye", folder)
    return _hand_eye(values, **provenance)


def _per_task(values: dict[str, Any], table: str | None, table_sha256: str | None) -> PerTask:
    entries = tuple(
        TaskCamera(
            suite=t["suite"], task_id=int(t["task_id"]), instructions=tuple(t["instructions"]), K=_matrix(t["K"]), c2w=_matrix(t["c2w"])
        )
        for t in values["tasks"]
    )
    suites = values.get("suites")
    return PerTask(
        entries=entries,
        image_size=_pair(values["image_size"]),
        suites=tuple(suites) if suites else None,
        table=table,
        table_sha256=table_sha256,
    )


def _hand_eye(values: dict[str, Any], table: str | None, table_sha256: str | None) -> HandEye:
    return HandEye(
        state_key=values["state_key"],
        position=_pair(values["position"]),
        axis_angle=_pair(values["axis_angle"]),
        K=_matrix(values["K"]),
        ee_from_camera=_matrix(values["ee_from_camera"]),
        image_size=_pair(values["image_size"]),
        table=table,
        table_sha256=table_sha256,
    )


def _matrix(rows: list[list[float]]) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(x) for x in r) for r in rows)


def _pair(values: list[int]) -> tuple[int, int]:
    a, b = values
    return int(a), int(b)


def recorder_profile(features: dict[str, Any]) -> DatasetProfile | None:
    """The profile of a dataset in the recorder's layout (per-frame calibration features beside each
    camera), or None when the dataset does not follow it."""
    prefix = RECORDER_RGB_KEY.format(camera="")
    cameras = []
    for key in features:
        if not key.startswith(prefix):
            continue
        cam = key[len(prefix) :]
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
    return DatasetProfile(name="g3vla_recorder", cameras=tuple(cameras), origin="recorder layout") if cameras else None

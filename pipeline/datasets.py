"""Resolve `--dataset NAME_OR_PATH` to a dataset folder and its profile."""

from __future__ import annotations

import json
import os
from pathlib import Path

from cache_schemas.errors import DatasetError
from cache_schemas.profiles import DatasetProfile, load_profile, recorder_profile

# The embedded default: LIBERO episodes this project records itself in the simulator.
EMBEDDED = ("libero",)


def data_home() -> Path:
    return Path(os.environ.get("G3VLA_DATA", "data"))


def embedded_root(name: str) -> Path:
    return data_home() / name


def resolve_dataset(name_or_path: str, profile_file: Path | None = None, cameras: list[str] | None = None) -> tuple[Path, DatasetProfile]:
    if name_or_path in EMBEDDED:
        root = embedded_root(name_or_path)
        if not (root / "meta" / "info.json").is_file():
            raise DatasetError(f"the embedded '{name_or_path}' dataset is not recorded yet at {root}; run `g3vla-cache record-libero --out {root}` (or `make cache`)")
    else:
        root = Path(name_or_path)
        if not root.exists():
            raise DatasetError(f"unknown dataset {name_or_path!r}: not a known name ({', '.join(EMBEDDED)}) and no such folder")
        if not (root / "meta" / "info.json").is_file():
            raise DatasetError(f"{root} is not a LeRobot v3 dataset (meta/info.json missing)")
    if profile_file is not None:
        profile = load_profile(profile_file)
    else:
        features = json.loads((root / "meta" / "info.json").read_text()).get("features", {})
        found = recorder_profile(features)
        if found is None:
            raise DatasetError(f"{root} has no per-frame calibration in the recorder's layout; describe its cameras with --profile FILE.json")
        profile = found
    return root, profile.select(cameras)

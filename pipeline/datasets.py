"""Resolve `--dataset NAME_OR_PATH` to a dataset folder and its profile."""

from __future__ import annotations

import json
import os
from pathlib import Path

from cache_schemas.errors import DatasetError
from cache_schemas.lerobot_dataset import info_path, is_lerobot_dataset
from cache_schemas.profiles import DatasetProfile, builtin_profile_names, load_profile, recorder_profile

# The embedded default: LIBERO episodes this project records itself in the simulator.
EMBEDDED = ("libero",)


def data_home() -> Path:
    return Path(os.environ.get("G3VLA_DATA", "data"))


def embedded_root(name: str) -> Path:
    return data_home() / name


# LeRobot's own converter to the v3.0 format this tool reads (lerobot 0.6.1).
V3_CONVERTER = "python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id=REPO_ID --root={root} --push-to-hub=false"


def resolve_dataset(name_or_path: str, profile: str | Path | None = None, cameras: list[str] | None = None) -> tuple[Path, DatasetProfile]:
    """The dataset folder and its profile: `profile` is a built-in profile name or a profile file;
    without one, the dataset must be in the recorder's layout."""
    if name_or_path in EMBEDDED:
        root = embedded_root(name_or_path)
        if not is_lerobot_dataset(root):
            raise DatasetError(
                f"the embedded '{name_or_path}' dataset is not recorded yet at {root}; "
                f"run `g3vla-cache record-libero --out {root}` (or `make cache`)"
            )
    else:
        root = Path(name_or_path)
        if not root.exists():
            raise DatasetError(f"unknown dataset {name_or_path!r}: not a known name ({', '.join(EMBEDDED)}) and no such folder")
        if not is_lerobot_dataset(root):
            raise DatasetError(f"{root} is not a LeRobot v3 dataset (meta/info.json missing)")
    info = json.loads(info_path(root).read_text())
    _check_format_version(root, str(info.get("codebase_version", "")))
    if profile is not None:
        chosen = load_profile(profile)
    else:
        found = recorder_profile(info.get("features", {}))
        if found is None:
            raise DatasetError(
                f"{root} has no per-frame calibration in the recorder's layout; name a built-in profile "
                f"({', '.join(builtin_profile_names())}) or a profile file with --profile"
            )
        chosen = found
    return root, chosen.select(cameras)


def _check_format_version(root: Path, version: str) -> None:
    """LeRobot v2.x datasets (openpi's LIBERO copy is v2.0) must be converted with LeRobot's own
    converter first; lerobot 0.6.1 reads v3.0 only."""
    if version.startswith("v2"):
        step = (
            " (a v2.0 dataset first needs LeRobot's v2.0->v2.1 step, convert_dataset_v20_to_v21 of lerobot <= 0.3)"
            if version == "v2.0"
            else ""
        )
        raise DatasetError(
            f"{root} is a LeRobot {version} dataset; this tool reads v3.0: convert it with LeRobot's v2.1->v3.0 converter, "
            f"`{V3_CONVERTER.format(root=root)}`{step}"
        )

"""Open a LeRobot v3 dataset on disk: the one opener of the pipeline's source and the trainer's
data, so both refuse a missing or unreadable dataset with the same one line."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

from cache_schemas.errors import DatasetError

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset


def info_path(root: Path) -> Path:
    """The file that makes a folder a LeRobot dataset: its features, counts and format version."""
    return Path(root) / "meta" / "info.json"


def is_lerobot_dataset(root: Path) -> bool:
    return info_path(root).is_file()


def open_lerobot_dataset(root: Path, repo_id: str | None = None, video_backend: str = "pyav") -> LeRobotDataset:
    """lerobot's own `LeRobotDataset` of the folder `root`, with every file already on disk
    (nothing is fetched); `repo_id` defaults to `local/<folder name>`."""
    root = Path(root)
    if not is_lerobot_dataset(root):
        raise DatasetError(f"no LeRobot dataset at {root} (meta/info.json missing)")
    # Imported here so that `g3vla-cache --help` and the trainer's cache reader stay light.
    from lerobot.datasets import LeRobotDataset

    logging.getLogger("lerobot").setLevel(logging.WARNING)
    try:
        return LeRobotDataset(repo_id or f"local/{root.name}", root=root, download_videos=False, video_backend=video_backend)
    except Exception as exc:  # noqa: BLE001 -- whatever LeRobot raises becomes one line for the user
        raise DatasetError(f"cannot open LeRobot dataset at {root}: {type(exc).__name__}: {_first_line(exc)}") from None


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""

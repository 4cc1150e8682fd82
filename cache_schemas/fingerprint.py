"""Dataset fingerprint: identifies the exact dataset a cache was built from, so the trainer and a
resumed build can refuse a cache whose dataset changed underneath it."""

from __future__ import annotations

import hashlib
from pathlib import Path

from cache_schemas.profiles import TASK_INDEX_KEY

# The metadata files of a LeRobot v3 dataset; any change of episodes, lengths or features shows here.
_METADATA_GLOBS = ("meta/info.json", "meta/tasks.parquet", "meta/episodes/*/*.parquet")


def dataset_fingerprint(root: Path, camera_keys: list[str]) -> str:
    """sha256 over the dataset's metadata files (path and content, in sorted order) and the feature
    keys the cache uses."""
    root = Path(root)
    h = hashlib.sha256()
    files = sorted({p for pattern in _METADATA_GLOBS for p in root.glob(pattern)})
    if not files:
        raise FileNotFoundError(f"no LeRobot metadata under {root}/meta")
    for path in files:
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    for key in camera_keys:
        h.update(key.encode())
    return h.hexdigest()


def profile_feature_keys(profile: dict) -> list[str]:
    """The features a profile's cameras use, in the order the fingerprint hashes them. `profile` is
    the profile as stored in the cache attributes (dataset.profile), so the pipeline and the
    trainer derive the same keys from the same data."""
    keys: list[str] = []
    for cam in profile["cameras"]:
        keys += [cam[k] for k in ("rgb_key", "depth_key", "intrinsics_key", "extrinsics_key") if cam.get(k)]
        if cam.get("hand_eye"):
            keys.append(cam["hand_eye"]["state_key"])
        if cam.get("per_task"):
            keys.append(TASK_INDEX_KEY)  # its instructions are in meta/tasks.parquet, hashed above
    return keys

import sys
from pathlib import Path

# Test helpers (synthetic_scene) import as top-level modules.
sys.path.insert(0, str(Path(__file__).parent))

import json
import os
import subprocess

import pytest

from cache_schemas.camera import ImageTransform

REPO = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "pipeline.cli"]


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory):
    """Factory: (dataset root, profile file) of the analytic scene stored under a transform."""
    from synthetic_scene import profile_json, write_lerobot_dataset

    made: dict = {}

    def make(stored: ImageTransform = ImageTransform.ROT180, episodes: int = 2, frames: int = 6):
        key = (stored, episodes, frames)
        if key not in made:
            base = tmp_path_factory.mktemp(f"synthetic_{stored.value}_{episodes}x{frames}")
            root = base / "dataset"
            write_lerobot_dataset(root, stored, episodes=episodes, frames=frames)
            profile = base / "profile.json"
            profile.write_text(json.dumps(profile_json(stored)))
            made[key] = (root, profile)
        return made[key]

    return make


def run_cli(*args: str, check: bool = True, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run `g3vla-cache` as a user would, in a fresh process."""
    proc = subprocess.run([*CLI, *map(str, args)], cwd=REPO, capture_output=True, text=True, env={**os.environ, **(env or {})})
    if check and proc.returncode != 0:
        raise AssertionError(f"g3vla-cache {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def cache_digest(path: Path) -> dict[str, str]:
    """sha256 of every file of a cache, except the creation time in the root attributes and the
    build lock: two builds of the same data must agree on everything else, byte for byte."""
    import hashlib

    digest = {}
    for f in sorted(Path(path).rglob("*")):
        if not f.is_file() or f.name == ".build.lock":
            continue
        rel = str(f.relative_to(path))
        data = f.read_bytes()
        if rel == "zarr.json":
            meta = json.loads(data)
            meta["attributes"]["g3vla_cache"].pop("created_at")
            data = json.dumps(meta, sort_keys=True).encode()
        digest[rel] = hashlib.sha256(data).hexdigest()
    return digest

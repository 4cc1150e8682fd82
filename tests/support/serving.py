"""Helpers of the serving tests: a tiny trained policy, a real `g3vla-serve`
process on 127.0.0.1, and observations built from a LeRobot dataset's own frames."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from cache_schemas.camera import ImageTransform, transform_image
from cache_schemas.observation import Observation
from support.cli import REPO
from support.trainer import run, tiny_recipe

OPENPI_PYTHON = Path(os.environ.get("G3VLA_OPENPI_PYTHON", REPO / ".venv-openpi" / "bin" / "python"))


def train_tiny(cache: Path, out: Path) -> Path:
    """A small policy trained for two steps (one per stage) on `cache`; returns the run folder."""
    result = run(cache, out, tiny_recipe(stage1_steps=1, stage2_steps=1))
    assert result.finished and (out / "policy.safetensors").is_file()
    return out


class ServerProcess:
    """`g3vla-serve --policy RUN --port 0 ...` in its own process; `.url` once it listens."""

    def __init__(self, policy: Path | str, *extra: str, timeout_s: float = 300.0):
        args = [sys.executable, "-m", "serving.cli", "--policy", str(policy), "--port", "0", *extra]
        env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen(args, cwd=REPO, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
        self.lines: list[str] = []
        ready = threading.Event()

        def read() -> None:
            for line in self.proc.stderr:
                self.lines.append(line.rstrip("\n"))
                if line.startswith("serving ") or line.startswith("error:"):
                    ready.set()
            ready.set()

        threading.Thread(target=read, daemon=True).start()
        if not ready.wait(timeout_s) or not self.lines or not self.lines[-1].startswith("serving "):
            self.close()
            raise AssertionError("the server did not start:\n" + "\n".join(self.lines[-20:]))
        self.address = self.lines[-1].split(" on ws://")[1].split()[0]
        self.url = f"ws://{self.address}"
        self.host, port = self.address.rsplit(":", 1)
        self.port = int(port)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=20)

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def lerobot_dataset(root: Path):
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset("local/dataset", root=root, download_videos=False, video_backend="pyav", return_uint8=True)


def observation_from_frame(item: dict, cache_attrs: dict) -> Observation:
    """The wire-format observation of a LeRobot frame: each camera's stored image turned back into
    the upright pinhole view (the profile's stored_from_pinhole undone), its K and camera-to-world
    from the frame's own calibration features, the raw state and the task."""
    images, intrinsics, extrinsics = {}, {}, {}
    for cam in cache_attrs["dataset"]["profile"]["cameras"]:
        stored = item[cam["rgb_key"]].numpy()
        stored = stored.transpose(1, 2, 0) if stored.shape[0] == 3 else stored  # LeRobot returns (3, H, W)
        assert stored.dtype == np.uint8
        images[cam["name"]] = transform_image(stored, ImageTransform.parse(cam["stored_from_pinhole"]).inverse())
        intrinsics[cam["name"]] = item[cam["intrinsics_key"]].numpy().reshape(3, 3)
        extrinsics[cam["name"]] = item[cam["extrinsics_key"]].numpy().reshape(4, 4)
    return Observation(
        images=images, intrinsics=intrinsics, extrinsics=extrinsics, state=item["observation.state"].numpy(), prompt=item["task"]
    )

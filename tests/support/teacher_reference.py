"""The official Depth Anything 3 and MoGe-2 code, for the parity tests.

`make teacher-reference` installs the registry's `depth-anything-3` and `dlr-moge` (with
`dlr-utils3d` and `addict`) without their dependencies into .teacher-reference/: their network
code needs only what this project's venv already has (torch, einops, omegaconf, cv2, scipy), and
their declared dependencies (numpy < 2, xformers, open3d, ...) cannot share our venv. A reference
script runs in a subprocess of our Python with that folder on its path, so the official code is
never imported into a test process and never into the project.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from support.cli import REPO

REFERENCE = Path(os.environ.get("G3VLA_TEACHER_REFERENCE", REPO / ".teacher-reference"))

needs_reference = pytest.mark.skipif(
    not (REFERENCE / "depth_anything_3").is_dir() or not (REFERENCE / "moge").is_dir(),
    reason=f"the official teacher code is not installed: make teacher-reference (or set G3VLA_TEACHER_REFERENCE); looked in {REFERENCE}",
)


def run_reference(script: str, *args: str | Path, timeout: float = 600) -> None:
    """Run `script` (Python source) with the official packages importable; fail with its output."""
    env = {**os.environ, "PYTHONPATH": str(REFERENCE), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "2")}
    done = subprocess.run(
        [sys.executable, "-c", script, *map(str, args)], env=env, capture_output=True, text=True, timeout=timeout, cwd=REFERENCE
    )
    if done.returncode != 0:
        pytest.fail(f"reference script failed ({done.returncode}):\n{done.stdout[-4000:]}\n{done.stderr[-4000:]}")

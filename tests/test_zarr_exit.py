"""A process that used a cache exits without a traceback even when zarr's IO thread is slow to stop
(cache_schemas/zarr_exit.py). Found as a refused build's one-line error followed by zarr's atexit
traceback on a loaded machine; here the thread is kept busy for longer than zarr waits for it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from support.cli import REPO

# zarr waits 0.2 s for its loop thread at exit; one second of work on that thread outlasts it.
BUSY_AT_EXIT = """
import sys, time
import zarr
from zarr.core import sync
{imports}
zarr.open_group(store=sys.argv[1], mode="w")
sync.loop[0].call_soon_threadsafe(time.sleep, 1.0)
"""


def _exit_stderr(tmp_path: Path, imports: str) -> str:
    script = BUSY_AT_EXIT.format(imports=imports)
    proc = subprocess.run([sys.executable, "-c", script, str(tmp_path / "store")], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc.stderr


@pytest.mark.slow  # a subprocess
def test_a_busy_zarr_io_thread_at_exit_prints_no_traceback(tmp_path: Path) -> None:
    assert "Traceback" not in _exit_stderr(tmp_path, "import cache_schemas.format")


@pytest.mark.slow
def test_without_the_patient_stop_zarr_prints_one(tmp_path: Path) -> None:
    """The control: the same exit without cache_schemas shows the failure the module prevents, so
    the test above would catch its loss (and a zarr that fixed it would show here)."""
    assert "Cannot close a running event loop" in _exit_stderr(tmp_path, "")

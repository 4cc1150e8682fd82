"""The project's commands as a user runs them, and the shape of their user errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CLI = [sys.executable, "-m", "pipeline.cli"]


def run_cli(*args: str, check: bool = True, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run `g3vla-cache` as a user would, in a fresh process."""
    proc = subprocess.run([*CLI, *map(str, args)], cwd=REPO, capture_output=True, text=True, env={**os.environ, **(env or {})})
    if check and proc.returncode != 0:
        raise AssertionError(f"g3vla-cache {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def invoke_build(*args: str | Path) -> tuple[int, str]:
    """`g3vla-cache build ARGS --quiet --executor serial` in this process: (exit status, stderr)."""
    from click.testing import CliRunner

    from pipeline.cli import main

    result = CliRunner().invoke(main, ["build", *map(str, args), "--quiet", "--executor", "serial"])
    return result.exit_code, result.stderr


def assert_one_line_error(code: int, stderr: str, *needles: str) -> None:
    """A user error: exit status 1 and exactly one `error: ...` line naming the problem."""
    assert code == 1, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    for needle in needles:
        assert needle in lines[0], lines[0]

"""How a test waits for what another process or thread does: poll until it holds.

A wait's limit guards against a hang; it is not how long the step should take. With a recording
beside the suite, starting Ray and a trial's env took over 300 s, so a limit sized to the step
would make a test's outcome depend on the machine's load. What ends a wait early is the thing
waited on having stopped: then it can never hold, and the failure says so at once.
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

HANG_S = 900
T = TypeVar("T")


def wait_until(
    ready: Callable[[], T], what: str, ended: Callable[[], str | None] = lambda: None, timeout: float = HANG_S, step_s: float = 0.05
) -> T:
    """Poll `ready` every `step_s` until it returns something true and return that. Fail naming
    `what`: at once when `ended` returns why what was to make it true has stopped, or after
    `timeout`."""
    deadline = time.monotonic() + timeout
    while True:
        gone = ended()  # looked at before `ready`: what it did before it stopped still counts
        if result := ready():
            return result
        if gone is not None:
            raise AssertionError(f"{what}: {gone} first")
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout:.0f} s")
        time.sleep(step_s)


def exited(proc: subprocess.Popen, log: Path | None = None) -> Callable[[], str | None]:
    """For `wait_until`'s `ended`: whether `proc` has exited, with the end of its log, or of its
    stderr where that is a pipe."""

    def why() -> str | None:
        if proc.poll() is None:
            return None
        if log is not None:
            tail = log.read_text(errors="replace")
        else:
            tail = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
        return f"the process exited (exit {proc.returncode}): {tail[-2000:]}"

    return why

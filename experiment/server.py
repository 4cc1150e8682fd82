"""The policy server of an evaluation step: `g3vla-serve` for a policy file on a free port, in a
command child that dies with this one (runtime/commands.py); ready once it prints the address it
listens on; stopped when the step ends, however it ends."""

from __future__ import annotations

import contextlib
import re
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

from cache_schemas.errors import G3VLAError
from runtime.commands import command_child

READY = re.compile(r"serving .* on (ws://\S+) \(GET /healthz\)")
START_TIMEOUT_S = 600  # loading a pi0 checkpoint on a busy machine takes minutes


@contextlib.contextmanager
def policy_server(policy: Path, log: Path, *, host: str = "127.0.0.1", device: str = "cpu", api_key: str | None = None) -> Iterator[str]:
    """Serve `policy` while the block runs; yields the server's ws:// address. Its output goes to `log`."""
    args = ["--policy", str(policy), "--host", host, "--port", "0", "--device", device]
    if api_key is not None:
        args += ["--api-key", api_key]
    start = log.stat().st_size if log.is_file() else 0  # the log keeps earlier attempts' output
    with open(log, "ab") as sink, command_child("server", "serving.cli", args, output=sink) as process:
        yield wait_until_serving(process, log, start)


def wait_until_serving(process: subprocess.Popen, log: Path, start: int = 0, timeout_s: float = START_TIMEOUT_S) -> str:
    """The address the server prints once listening (to `log`, after byte `start`)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        output = log.read_bytes()[start:].decode(errors="replace")
        found = READY.search(output)
        if found:
            return found.group(1)
        if process.poll() is not None:
            lines = output.strip().splitlines()
            raise G3VLAError(
                f"the policy server exited with status {process.returncode} before serving: "
                f"{lines[-1] if lines else 'no output'} (log: {log})"
            )
        time.sleep(0.2)
    raise G3VLAError(f"the policy server did not start serving within {timeout_s:.0f} s (log: {log})")

"""Command children: a Python module run as `__main__` in a child process that dies with this one.

`command_child` starts `python -m runtime.commands FD NAME MODULE ARGS...`, which names the process,
watches FD (the read end of a pipe whose write end only this process holds: the one parent-death
mechanism, runtime/children.py) and then runs MODULE as `__main__`. The child is stopped when the
block ends, however it ends; if this process dies first, the kernel closes the pipe and the child
kills itself.
"""

from __future__ import annotations

import os
import runpy
import subprocess
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import IO

from runtime.children import die_when_closed, name_process

STOP_TIMEOUT_S = 10  # from SIGTERM to SIGKILL


@contextmanager
def command_child(name: str, module: str, args: Sequence[str], *, output: IO[bytes]) -> Iterator[subprocess.Popen]:
    """`python -m module args` while the block runs, named `g3vla-<name>`, its stdout and stderr
    into `output`."""
    watched, held = os.pipe()  # both close on exec: only the child is handed `watched`
    try:
        command = [sys.executable, "-m", "runtime.commands", str(watched), name, module, *args]
        process = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=output, stderr=output, pass_fds=(watched,))
    except BaseException:
        os.close(held)
        raise
    finally:
        os.close(watched)
    try:
        yield process
    finally:
        stop_command(process)
        os.close(held)


def stop_command(process: subprocess.Popen, timeout_s: float = STOP_TIMEOUT_S) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def main(argv: list[str]) -> None:
    fd, name, module, args = int(argv[0]), argv[1], argv[2], argv[3:]
    name_process(f"g3vla-{name}")
    die_when_closed(fd)  # a parent already gone reads end of file at once: no race with its death
    sys.argv = [module, *args]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])

"""Child processes that can be supervised: named in `ps`, dying with their parent, and described in
one line when they die.

A child that outlived a killed parent would go on writing beside the rerun (a build's shard, an
evaluation's trial nobody records), so every child watches its parent and kills itself when the
parent is gone.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import threading
from collections.abc import Callable
from multiprocessing.context import BaseContext
from multiprocessing.process import BaseProcess
from typing import Any


class ChildDied(Exception):
    """A supervised child process died without reporting an error of its own."""


def start_child(ctx: BaseContext, name: str, target: Callable[..., None], *args: Any) -> BaseProcess:
    """Start `target(*args)` in a child process named `name` that dies with this process."""
    process = ctx.Process(target=_child_main, args=(name, target, args), name=name, daemon=True)
    process.start()
    return process


def _child_main(name: str, target: Callable[..., None], args: tuple) -> None:
    name_process(f"g3vla-{name}")
    die_with_parent()
    target(*args)


def name_process(name: str) -> None:
    """The name `ps`, `top` and /proc/PID/comm show (Linux; 15 characters)."""
    try:
        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME
    except (OSError, AttributeError):
        pass


def die_with_parent() -> None:
    """Kill this process as soon as the process that started it is gone (the one watch)."""
    parent = mp.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def how_it_ended(exitcode: int) -> str:
    return f"was killed by {signal.Signals(-exitcode).name}" if exitcode < 0 else f"exited with status {exitcode}"


def raise_if_dead(children: dict[str, BaseProcess], what: str) -> None:
    """ChildDied naming the first of `children` that ended in failure: "<what> <name> (pid P) was killed by SIGKILL"."""
    for name, p in children.items():
        if p.exitcode is not None and p.exitcode != 0:
            raise ChildDied(f"{what} {name} (pid {p.pid}) {how_it_ended(p.exitcode)}")


def stop_children(children: list[BaseProcess], timeout: float = 10) -> None:
    for p in children:
        if p.is_alive():
            p.kill()
    for p in children:
        p.join(timeout=timeout)

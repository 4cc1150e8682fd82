"""Child processes that can be supervised: named in `ps`, dying with their parent, and described in
one line when they die.

A child that outlived a killed parent would go on writing beside the rerun (a build's shard, an
evaluation's trial nobody records, a policy server on a port), so every child dies with its parent,
by one mechanism: it holds the read end of a pipe whose write end only its parent holds, and a
thread of its own kills it when that pipe reads end of file. The kernel closes the write end when
the parent ends, however it ends (SIGKILL too). multiprocessing children already hold such a pipe
(their parent sentinel; under forkserver too, where it is held by the process that asked for the
child, not by the fork server); command children get one from `runtime/commands.py`. A grandchild
watches its own parent, so a kill runs down the tree.

Not PR_SET_PDEATHSIG: it fires when the *thread* that created the child ends, so a child started
by a thread that ends first (a scheduler's step, a build run in a thread) would be killed early;
under forkserver its parent is the fork server, not the process that asked for it. The pipe belongs
to the process, whichever of its threads made it.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import threading
from collections.abc import Callable
from multiprocessing.connection import wait
from multiprocessing.context import BaseContext
from multiprocessing.process import BaseProcess
from typing import Any


class ChildDied(Exception):
    """A supervised child process died without reporting an error of its own."""


def start_child(ctx: BaseContext, name: str, target: Callable[..., None], *args: Any) -> BaseProcess:
    """Start `target(*args)` in a child process named `name` that dies with this process. It is
    daemonic, so it starts no multiprocessing children of its own."""
    process = ctx.Process(target=_child_main, args=(name, target, args), name=name, daemon=True)
    process.start()
    return process


def _child_main(name: str, target: Callable[..., None], args: tuple) -> None:
    name_process(f"g3vla-{name}")
    die_when_closed(mp.parent_process().sentinel)
    use_thread_locks_for_progress_bars()
    target(*args)


def name_process(name: str) -> None:
    """The name `ps`, `top` and /proc/PID/comm show (Linux; 15 characters)."""
    try:
        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME
    except (OSError, AttributeError):
        pass


def die_when_closed(fd: int) -> None:
    """SIGKILL this process as soon as `fd`, the read end of a pipe whose write end only its parent
    holds, reads end of file: the parent is gone."""

    def watch() -> None:
        wait([fd])
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def use_thread_locks_for_progress_bars() -> None:
    """tqdm's class-wide lock, made on a process's first bar (the datasets library makes bars while
    a dataset opens), is a multiprocessing lock by default: a named semaphore that the parent's
    resource tracker then reports leaked when this child is killed, beside the one line that says
    why. A child shares its bars with no process (it is daemonic: it can start none), so a thread
    lock is all it needs."""
    from tqdm import tqdm

    tqdm.set_lock(threading.RLock())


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

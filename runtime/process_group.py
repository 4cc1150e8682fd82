"""A group of cooperating child processes and the parent's watch over them.

The parent chooses the start method (and, under forkserver, what the fork server imports once for
every child); a child never sets one. The children talk over queues made here and report to the
parent over one event queue. A child's own failure is sent as one event and raised in the parent
as the error it was (the kinds named in `user_errors`) or with its traceback (anything else: a
bug); a child that died without a word (killed, out of memory) is raised as ChildDied naming it.
Either way the caller learns of it on its next `next_event`, never after a hang. Closing the group
kills what is left of it.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import traceback
from collections.abc import Callable, Sequence
from multiprocessing.process import BaseProcess
from typing import Any

from runtime.children import ChildDied, raise_if_dead, start_child, stop_children

ERROR = "error"  # the event kind of a child's own failure: ("error", exception)


class ProcessGroup:
    def __init__(
        self, what: str, *, start_method: str = "spawn", preload: Sequence[str] = (), user_errors: tuple[type[BaseException], ...] = ()
    ):
        """`what`: how a child is called in an error ("build stage process"). `preload`: modules the
        fork server imports before it forks any child (forkserver only), so each starts warm."""
        self.what, self.user_errors = what, user_errors
        self.ctx = mp.get_context(start_method)
        if preload:
            self.ctx.set_forkserver_preload(list(preload))
        self.children: dict[str, BaseProcess] = {}
        self._queues: list[mp.Queue] = []
        self.events = self.queue()

    def queue(self, maxsize: int = 0) -> mp.Queue:
        """A queue between the group's processes (closed with the group)."""
        q = self.ctx.Queue(maxsize)
        self._queues.append(q)
        return q

    def start(self, name: str, main: Callable[..., None], *args: Any) -> None:
        """`main(*args)` in a child named `name`."""
        self.children[name] = start_child(self.ctx, name, _report_failure, self.events, self.what, self.user_errors, main, args)

    def next_event(self, timeout_s: float) -> tuple | None:
        """The next event a child sent, or None after `timeout_s` without one. Raises a child's
        reported error, or ChildDied for a child that died without one. Every child is checked on
        every call, not only when no event comes: the others keep the events flowing, and a caller
        that notices a dead child only at its end has run on for nothing."""
        self._raise_if_one_died(timeout_s)
        try:
            event = self.events.get(timeout=timeout_s)
        except queue.Empty:
            return None
        if event[0] == ERROR:
            raise event[1]
        return event

    def join(self, timeout_s: float) -> None:
        for p in self.children.values():
            p.join(timeout=timeout_s)

    def close(self) -> None:
        for q in self._queues:
            q.cancel_join_thread()  # never block this process's exit on a queue no one reads any more
        stop_children(list(self.children.values()))

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _raise_if_one_died(self, timeout_s: float) -> None:
        try:
            raise_if_dead(self.children, self.what)
        except ChildDied as died:
            # The others are stopped first: left running, they would keep the events (and the work)
            # coming while this looks for the dead child's own error, and a build would go on to its
            # end before the death was raised.
            stop_children(list(self.children.values()))
            # A child that failed by itself sent its error before exiting: raise that one, not the bare exit status.
            while True:
                try:
                    event = self.events.get(timeout=timeout_s)
                except queue.Empty:
                    raise died from None
                if event[0] == ERROR:
                    raise event[1] from None


def _report_failure(
    events: mp.Queue, what: str, user_errors: tuple[type[BaseException], ...], main: Callable[..., None], args: tuple
) -> None:
    """A child of the group: a failure goes to the parent as one event, then the child exits 1."""
    try:
        main(*args)
    except BaseException as exc:  # noqa: BLE001 -- every failure goes to the parent, as one error
        events.put((ERROR, _portable(exc, what, user_errors)))
        events.close()
        events.join_thread()
        os._exit(1)  # not the queues' exit handlers: a queue to a stopped reader would block them


def _portable(exc: BaseException, what: str, user_errors: tuple[type[BaseException], ...]) -> BaseException:
    """The exception as the parent should raise it: a user error as it is, anything else with its
    traceback (it is a bug)."""
    if isinstance(exc, user_errors):
        return type(exc)(*exc.args)
    return RuntimeError(f"{what} {mp.current_process().name} failed:\n{''.join(traceback.format_exception(exc))}")

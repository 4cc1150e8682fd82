"""Errors a user can act on. Each message is one line that names the problem; the CLIs print it and
exit non-zero instead of showing a traceback."""

import functools
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

import click

_P = ParamSpec("_P")
_R = TypeVar("_R")

_WORKER_TRACEBACK = "\nOriginal Traceback"


class G3VLAError(Exception):
    """Base of every error that is the input's fault rather than a bug."""

    def __init__(self, message: str = ""):
        super().__init__(_users_line(str(message)))


class CacheError(G3VLAError):
    """The cache is missing, malformed, incomplete, or belongs to another dataset or build."""


class DamagedCacheError(CacheError):
    """Bytes of a finished cache are no longer the bytes that were written (a checksum, a size or a
    file does not match): the message names the cache, the array, the shard and the repair command."""


class DatasetError(G3VLAError):
    """The dataset, its profile, or its calibration cannot be used as asked."""


class TeacherError(G3VLAError):
    """A teacher cannot be built (unknown name, bad checkpoint)."""


def read_json_file(path: Path, what: str, missing: str = "") -> Any:
    """The JSON in `path`; a missing file or invalid JSON is a G3VLAError naming `what` (e.g.
    "recipe") and the path, plus `missing` (where it was looked for) when there is no file."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise G3VLAError(f"{what} {path} does not exist{missing}") from None
    except json.JSONDecodeError as exc:
        raise G3VLAError(f"{what} {path} is not valid JSON: {exc}") from None


def _users_line(message: str) -> str:
    """The one line for the user. torch's DataLoader re-raises a worker's exception in the main
    process as `type(text)`, where text is the worker's whole traceback ending in
    `module.Type: message`; that last line's message is what the user must see."""
    if _WORKER_TRACEBACK not in message:
        return message
    last = message.rstrip().splitlines()[-1]
    return last.split(": ", 1)[1] if ": " in last else last


def exit_on_user_error(command: Callable[_P, _R]) -> Callable[_P, _R]:
    """Wraps a command-line entry point: a G3VLAError becomes `error: <its line>` on stderr and exit
    status 1; anything else is a bug and keeps its traceback."""

    @functools.wraps(command)
    def wrapper(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        try:
            return command(*args, **kwargs)
        except G3VLAError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise SystemExit(1) from None

    return wrapper


class _OneLineUsageErrors:
    """A click command whose argument errors (a bad type or range, an unknown option) are one
    `error: ...` line and exit status 1, like every other user error, instead of click's usage block."""

    def main(self, *args: Any, **kwargs: Any) -> Any:
        kwargs.pop("standalone_mode", None)
        try:
            return super().main(*args, standalone_mode=False, **kwargs)  # type: ignore[misc]
        except click.exceptions.Exit as exc:
            sys.exit(exc.exit_code)
        except click.ClickException as exc:
            print(f"error: {' '.join(exc.format_message().split())}", file=sys.stderr)
            sys.exit(1)
        except click.Abort:
            print("error: aborted", file=sys.stderr)
            sys.exit(1)


class OneLineCommand(_OneLineUsageErrors, click.Command):
    """A command (`@click.command(cls=OneLineCommand)`) with one-line argument errors."""


class OneLineGroup(_OneLineUsageErrors, click.Group):
    """A group whose subcommands' argument errors, raised up to its `main`, are one line too."""


class FiniteFloatRange(click.FloatRange):
    """click's FloatRange, refusing NaN and infinities too: NaN passes every range comparison, and a
    NaN timeout or count would make its user wait forever or compute nonsense."""

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{number} is not a finite number", param, ctx)
        return number

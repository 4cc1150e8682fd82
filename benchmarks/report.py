"""Shared output of the benchmark scripts."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path


def write_json(path: Path | None, result: dict) -> None:
    """Write `result` to `path` (when given) for `make bench` to collect."""
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))


def int_list(minimum: int) -> Callable[[str], list[int]]:
    """An argparse type for a comma-separated list of whole numbers, each at least `minimum`: a bad
    list is a one-line usage error before any work starts, not a traceback part-way through."""

    def parse(text: str) -> list[int]:
        try:
            values = [int(v) for v in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of whole numbers") from None
        if any(v < minimum for v in values):
            raise argparse.ArgumentTypeError(f"{text!r}: every number must be at least {minimum}")
        return values

    return parse

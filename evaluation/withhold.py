"""Cameras withheld from the policy: the control that shows what it looks at. A withheld camera
reaches the server as a uniform mid-grey image of its true size (cache_schemas.observation.MID_GREY
in every channel) with its true K and camera-to-world (evaluation/observation.py), so only what the
image shows is taken away, never where the camera is.

A trial's `withhold` is the tuple of the camera names withheld, in the simulator's camera order;
() withholds nothing, and is what a record written before withholding existed reads as. On the
command line and in a spec a condition is `none`, `images` (every camera), or camera names joined
by `+` (`wrist`, `agentview+wrist`); `--withhold none,wrist` runs each trial under both.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from evaluation.protocol import EvaluationError
from libero_sim.simulator import CAMERAS

Withhold = tuple[str, ...]
NOTHING, EVERY_CAMERA = "none", "images"


def parse_condition(text: str, where: str) -> Withhold:
    """One condition (`none`, `images`, `wrist`, `agentview+wrist`) as its camera names, in CAMERAS order."""
    text = text.strip()
    if text == NOTHING:
        return ()
    if text == EVERY_CAMERA:
        return tuple(CAMERAS)
    names = [n.strip() for n in text.split("+")]
    unknown = [n for n in names if n not in CAMERAS]
    if unknown or len(set(names)) != len(names):
        raise EvaluationError(
            f"{where}: {text!r} is not a set of cameras to withhold; give {NOTHING}, {EVERY_CAMERA} or camera names "
            f"joined by + ({', '.join(CAMERAS)})"
        )
    return tuple(c for c in CAMERAS if c in names)


def parse_conditions(texts: Iterable[str], where: str) -> list[Withhold]:
    """Several conditions, each once (`none,wrist` from the command line, a spec's list)."""
    conditions = [parse_condition(t, where) for t in texts]
    if not conditions or len(set(conditions)) != len(conditions):
        raise EvaluationError(f"{where}: give distinct conditions, at least one (got {', '.join(label(c) for c in conditions) or 'none'})")
    return conditions


def in_order(conditions: Iterable[Withhold]) -> list[Withhold]:
    """Conditions as tables list them: nothing withheld first, then by how many cameras and by name."""
    return sorted(set(conditions), key=lambda w: (len(w), w))


def label(withhold: Sequence[str]) -> str:
    """How tables and figures name a condition: `none`, `wrist`, `agentview+wrist`."""
    return "+".join(withhold) or NOTHING


def check_against_server(conditions: Iterable[Withhold], server_cameras: Sequence[str]) -> None:
    """Withholding a camera the policy never gets would change nothing the record claims it did."""
    missing = sorted({c for w in conditions for c in w} - set(server_cameras))
    if missing:
        taken = ", ".join(server_cameras) or "no camera"
        raise EvaluationError(f"cannot withhold {', '.join(missing)}: the policy server takes only {taken}")

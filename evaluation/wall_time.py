"""Where an evaluation's time went, from its trial records alone (`started_at`, `wall_s`, `timing`).

The clock time is the union of the trials' intervals: with several clients the trials overlap and
count once, and a pause between an interrupted run and its resumption counts not at all, so the
figure is the time the evaluation was running, whatever its history."""

from __future__ import annotations

from typing import Any

# The parts of a trial's `timing` (evaluation/trial.py Timing) the results document reports.
PARTS = ("env_step", "request", "reset")


def running_s(records: list[dict[str, Any]]) -> float:
    """Seconds during which at least one of `records` (at least one) ran."""
    spans = sorted((r["started_at"], r["started_at"] + r["wall_s"]) for r in records)
    total, (start, end) = 0.0, spans[0]
    for s, e in spans[1:]:
        if s > end:
            total, start = total + end - start, s
        end = max(end, e)
    return total + end - start


def wall_time(records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Over the trials that say when they started: their count, the clock time running, the trials'
    own seconds summed, the mean overlap (trial seconds per clock second: the clients kept busy)
    and each part's share of the seconds of the trials that report their parts. None when no trial says when it started."""
    timed = [r for r in records if r.get("started_at") is not None and r.get("wall_s") is not None]
    if not timed:
        return None
    trial_s = sum(r["wall_s"] for r in timed)
    split = [r for r in timed if r.get("timing")]
    split_s = sum(r["wall_s"] for r in split)
    parts = {p: sum(r["timing"].get(p, 0.0) for r in split) for p in PARTS}
    running = running_s(timed)
    return {
        "trials": len(timed),
        "running_s": running,
        "trial_s": trial_s,
        "overlap": trial_s / running if running else None,
        "shares": {p: s / split_s for p, s in parts.items()} if split_s else {},
    }

"""Trial results: one JSON line per finished trial in `<out>/results.jsonl`, appended, flushed and
fsynced when the trial ends, by the one process that collects results (so lines never
interleave). A killed run leaves at most a torn last line, which reading ignores and the next
append starts after; a rerun skips the trials already there. Reading checks each trial record
against its schema (TrialRecord) and refuses a trial written twice."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cache_schemas.errors import G3VLAError
from cache_schemas.validation import NonNegative, Positive, parse, schema
from evaluation.protocol import EvaluationError, TrialSpec
from evaluation.withhold import label
from libero_sim.placements import BENCHMARK

RESULTS = "results.jsonl"
RUN = "run.json"
CAMERA_SHIFTS = "camera_shifts.json"  # the bands of each camera shift a folder's trials ran under, by name
LOCK = ".lock"


def results_path(out: Path) -> Path:
    return Path(out) / RESULTS


@schema
@dataclass(frozen=True)
class TrialRecord:
    """What a report counts in a trial's line (which holds more: timing, video, seed, ...)."""

    suite: str
    task_id: NonNegative
    trial: NonNegative
    task: str
    success: bool  # strictly: a 1 or "yes" is no success, and no failure either
    steps: NonNegative
    max_steps: Positive
    error: str | None
    camera_shift: str = "none"  # results written before camera shifts have no such key: the fixed camera
    withhold: tuple[str, ...] = ()  # the cameras sent as mid-grey images; none in results written before withholding
    placements: str = BENCHMARK  # where the objects started (libero_sim/placements.py); before placements: the init states


KEY_FIELDS = ("suite", "task_id", "trial")  # with camera_shift, withhold and placements, a trial's identity
RECORD_FIELDS = tuple(f.name for f in dataclasses.fields(TrialRecord))
TrialKey = tuple[str, int, int, str, tuple[str, ...], str]


def trial_key(record: dict[str, Any]) -> TrialKey:
    """A record's TrialSpec.key."""
    return (*(record[k] for k in KEY_FIELDS), record.get("camera_shift", "none"), withheld(record), placed(record))


def placed(record: dict[str, Any]) -> str:
    """The placements a trial record started from (the benchmark's init states in records written before placements)."""
    return record.get("placements", BENCHMARK)


def withheld(record: dict[str, Any]) -> tuple[str, ...]:
    """The cameras a trial record says were withheld (none in records written before withholding)."""
    return tuple(record.get("withhold") or ())


@dataclass(frozen=True)
class Trials:
    records: list[dict[str, Any]]  # in the order they were written
    skipped: int  # JSON lines that are no trial records (no suite, task_id and trial): not counted


def read_trials(out: Path) -> Trials:
    """The finished trials of a results file. A torn last line (a killed run) is ignored; a line
    that is no trial record is skipped and counted; a trial record that is malformed (a success
    that is not a boolean) or repeats an earlier trial is an EvaluationError naming the line."""
    path = results_path(out)
    if not path.is_file():
        return Trials([], 0)
    records, skipped, first_line = [], 0, {}
    lines = path.read_text().split("\n")
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if i < len(lines) - 1:  # only the last line, written when the run was killed, may be torn
                raise EvaluationError(f"{path} line {i + 1} is not JSON; it is not a results file of g3vla-eval") from None
            continue
        if not isinstance(record, dict) or not all(k in record for k in KEY_FIELDS):
            skipped += 1
            continue
        try:
            parse(TrialRecord, {k: record[k] for k in RECORD_FIELDS if k in record}, f"{path} line {i + 1}")
        except G3VLAError as exc:
            raise EvaluationError(str(exc)) from None
        key = trial_key(record)
        if key in first_line:
            withheld = f" with {label(key[4])} withheld" if key[4] else ""
            withheld += f" from {key[5]} placements" if key[5] != BENCHMARK else ""
            raise EvaluationError(
                f"{path} line {i + 1} repeats trial {key[2]} of {key[0]}:{key[1]} at camera shift {key[3]}{withheld} "
                f"(line {first_line[key]}): each trial is counted once"
            )
        first_line[key] = i + 1
        records.append(record)
    return Trials(records, skipped)


def read_results(out: Path) -> list[dict[str, Any]]:
    """The finished trials' records (read_trials)."""
    return read_trials(out).records


def finished_keys(out: Path) -> set[TrialKey]:
    return {trial_key(r) for r in read_results(out)}


class ResultsLog:
    """Appends trial records; opening it cuts a torn last line left by a killed run (that trial
    was not finished, so it runs again). One writer per folder: an advisory flock, which the
    kernel drops when its holder dies, refuses a second run on the same folder."""

    def __init__(self, out: Path) -> None:
        path = results_path(out)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = os.open(Path(out) / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._lock)
            raise EvaluationError(f"another g3vla-eval is writing to {out}; wait for it or use another --out") from None
        if path.is_file():
            data = path.read_bytes()
            if data and not data.endswith(b"\n"):
                with open(path, "r+b") as f:
                    f.truncate(data.rfind(b"\n") + 1)
        self._file = open(path, "ab")

    def append(self, record: dict[str, Any]) -> None:
        self._file.write((json.dumps(record, sort_keys=True) + "\n").encode())
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()
        os.close(self._lock)

    def __enter__(self) -> ResultsLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_run(out: Path, run: dict[str, Any]) -> None:
    """Record the run's settings on the first run; refuse a rerun whose settings differ (its
    trials would not be comparable with the ones already there)."""
    path = Path(out) / RUN
    if path.is_file():
        previous = json.loads(path.read_text())
        changed = sorted(k for k in run if previous.get(k) != run[k])
        if changed:
            raise EvaluationError(
                f"{out} holds results of a run with other settings "
                f"({', '.join(f'{k}: {previous.get(k)!r} -> {run[k]!r}' for k in changed)}); use another --out"
            )
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(run, indent=2, sort_keys=True))
    tmp.replace(path)


def check_camera_shifts(out: Path, shifts: dict[str, dict]) -> None:
    """Record the bands of each camera shift a run uses by name (levels included); refuse a name
    that the folder's earlier trials used with other bands. A rerun may add shifts."""
    path = Path(out) / CAMERA_SHIFTS
    known = json.loads(path.read_text()) if path.is_file() else {}
    changed = sorted(name for name in shifts if name in known and known[name] != shifts[name])
    if changed:
        raise EvaluationError(
            f"{out} holds trials of camera shift(s) {', '.join(changed)} with other bands; rename the spec file or use another --out"
        )
    if set(shifts) - set(known):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps({**known, **shifts}, indent=2, sort_keys=True))
        tmp.replace(path)


def pending(specs: list[TrialSpec], out: Path) -> list[TrialSpec]:
    done = finished_keys(out)
    return [s for s in specs if s.key not in done]

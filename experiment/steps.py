"""A step of an experiment, identified by its inputs, and its folder.

The key is the sha256 of the canonical JSON (sorted keys, no spaces) of the step's kind and
everything that determines its output, the keys of the steps it reads included; so a changed input
anywhere upstream is a new key, and a new folder, never a silent reuse. A step's folder
`<kind>-<name>-<key[:12]>/` holds `step.json` (its inputs, written when it first starts) and
`done.json`, written last and atomically: a folder without it is unfinished, and the step's own
resume (recording parts, cache shards, training checkpoints, evaluation trials) picks it up.

A step's inputs and options are typed per kind (experiment/step_inputs.py, which also says what a
key holds and how it may change): FORMAT below is part of every key, and raising it is how a
change of an input's meaning is made, never another field left out of the key while unset.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from cache_schemas.errors import G3VLAError
from experiment.step_inputs import StepInputs, StepOptions, keyed

STEP_FILE, DONE_FILE = "step.json", "done.json"
# Part of every key: raise it when an input or a step's output changes meaning, so old folders are not reused.
FORMAT = 1


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


@dataclass(frozen=True)
class ExperimentStep:
    name: str  # human part of the folder name, e.g. "full-seed0"
    inputs: StepInputs  # what determines the output: hashed
    options: StepOptions | None = None  # how it runs (workers, clients): not hashed

    @property
    def kind(self) -> str:  # record | cache | align | train | eval
        return self.inputs.KIND

    @property
    def deps(self) -> tuple[str, ...]:
        """The keys of the steps whose outputs it reads."""
        return self.inputs.deps

    @property
    def lane(self) -> str:
        """Steps of one lane run one at a time (experiment/scheduler.py)."""
        return self.inputs.LANE

    @property
    def key(self) -> str:
        return hashlib.sha256(canonical_json({"format": FORMAT, "kind": self.kind, "inputs": keyed(self.inputs)}).encode()).hexdigest()

    @property
    def folder_name(self) -> str:
        return f"{self.kind}-{self.name}-{self.key[:12]}"

    @property
    def title(self) -> str:
        return f"{self.kind} {self.name}"


def is_done(folder: Path) -> bool:
    return (Path(folder) / DONE_FILE).is_file()


def read_done(folder: Path) -> dict[str, Any] | None:
    path = Path(folder) / DONE_FILE
    return json.loads(path.read_text()) if path.is_file() else None


def claim(folder: Path, step: ExperimentStep) -> bool:
    """Make the step's folder with its step.json, or check the one there is this step's (a 12-digit
    prefix is not the whole key). Returns whether an earlier attempt had started it."""
    path = Path(folder) / STEP_FILE
    if path.is_file():
        if json.loads(path.read_text()).get("key") != step.key:
            raise G3VLAError(f"{folder} holds another step (its {STEP_FILE} has another key); move it away")
        return True
    write_json_atomic(
        path,
        {
            "kind": step.kind,
            "name": step.name,
            "key": step.key,
            "inputs": keyed(step.inputs),
            "deps": list(step.deps),
            "options": {} if step.options is None else asdict(step.options),
            "format": FORMAT,
        },
    )
    return False


def mark_done(folder: Path, step: ExperimentStep, wall_s: float, resumed: bool) -> None:
    """`wall_s`: the finishing attempt's seconds (an interrupted attempt's time is not counted)."""
    write_json_atomic(
        Path(folder) / DONE_FILE, {"key": step.key, "finished_at": time.time(), "wall_s": round(wall_s, 3), "resumed": resumed}
    )


def write_json_atomic(path: Path, value: Any) -> None:
    """Written, fsynced and renamed into place: the file is whole or absent."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(json.dumps(value, indent=1, sort_keys=True))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)

"""Folders of evaluation results made by hand, and `g3vla-eval compare` on them in this process."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from evaluation.results import ResultsLog


def trial_record(task: int, trial: int, success: bool, shift: str = "none", seed: int = 7) -> dict:
    """A results.jsonl line of g3vla-eval (the fields a trial record carries that compare reads)."""
    return {
        "suite": "libero_object",
        "task_id": task,
        "trial": trial,
        "init_state": trial,
        "task": f"task {task}",
        "success": success,
        "max_steps": 280,
        "steps": 1,
        "error": None,
        "camera_shift": shift,
        "seed": seed,
    }


def results_folder(path: Path, records: list[dict]) -> Path:
    with ResultsLog(path) as log:
        for r in records:
            log.append(r)
    return path


def run_compare(*args: str) -> SimpleNamespace:
    from click.testing import CliRunner

    from evaluation.cli import main

    result = CliRunner().invoke(main, ["compare", *args])
    return SimpleNamespace(returncode=result.exit_code, stdout=result.stdout, stderr=result.stderr)

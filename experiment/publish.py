"""`g3vla-experiment publish DIR`: copy an experiment folder's finished records into the committed
records folder (experiments/results/<experiment>/<variant>-seed<k>/), where the results document
reads them. A checkout may lose runs/; these few files are what the figures are made from.

Per training run whose final evaluation is done, of any `run` of the folder (an earlier one with
other --variants or --seeds too: experiment/index.py linked_runs): the evaluation's results.jsonl and run.json, and
the training's metrics.jsonl as training.jsonl (its losses and step times: the loss curves and the
training-time table). Checkpoint evaluations and videos stay behind. A folder already published is
replaced only by records that hold every trial it holds, so a shorter rerun cannot lose trials, and
a file already as published is left alone, so publishing again (each resumed evaluation of
`run --publish`) copies only what changed.
"""

from __future__ import annotations

import filecmp
import os
import shutil
from pathlib import Path

from cache_schemas.errors import G3VLAError
from evaluation.results import RESULTS, finished_keys
from experiment.index import linked_runs, read_index, run_label
from experiment.steps import is_done

RUN_FILE = "run.json"
TRAINING = "training.jsonl"  # the training's metrics.jsonl (trainer/metrics.py)


def publish(out: Path, records: Path) -> list[Path]:
    """Copy each finished (variant, seed)'s records; return the folders that changed, by variant and seed."""
    out, records = Path(out), Path(records)
    experiment = read_index(out)["experiment"]
    written = []
    for variant, seed, training, evaluation in linked_runs(out):
        if not is_done(evaluation):
            continue
        folder = records / experiment / run_label(variant, seed)
        _check_keeps_every_trial(folder, evaluation)
        sources = {RESULTS: evaluation / RESULTS, RUN_FILE: evaluation / RUN_FILE}
        if is_done(training):
            sources[TRAINING] = training / "metrics.jsonl"
        if _copy(sources, folder):
            written.append(folder)
    return written


def _check_keeps_every_trial(folder: Path, evaluation: Path) -> None:
    if not (folder / RESULTS).is_file():
        return
    lost = finished_keys(folder) - finished_keys(evaluation)
    if lost:
        raise G3VLAError(
            f"{folder} holds {len(lost)} trial(s) that {evaluation} lacks; publishing would lose them "
            "(move the folder away first if that is meant)"
        )


def _copy(sources: dict[str, Path], folder: Path) -> bool:
    """Each file that differs from its source, through a temporary name and an atomic rename, so a
    reader sees old or new, never half; whether any was copied."""
    folder.mkdir(parents=True, exist_ok=True)
    changed = [name for name, source in sources.items() if not _same_bytes(source, folder / name)]
    for name in changed:
        tmp = folder / f".{name}.tmp"
        shutil.copyfile(sources[name], tmp)
        os.replace(tmp, folder / name)
    return bool(changed)


def _same_bytes(source: Path, copy: Path) -> bool:
    return copy.is_file() and filecmp.cmp(source, copy, shallow=False)

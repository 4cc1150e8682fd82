"""Where a human finds things in an experiment folder, written when a run starts:

steps.json                the plan of the latest `run`: every step (kind, name, key, folder, the
                          folders it reads), per (variant, seed) its training and evaluation
                          folders, and each variant's baseline (the baseline trained on the same
                          data); `g3vla-experiment report` reads it
runs/<variant>-seed<k>    symlink to the training run (g3vla-train's --out: metrics.jsonl,
                          loss.png, policy.safetensors, checkpoints/)
evals/<variant>-seed<k>[-step<N>]   symlink to the evaluation (g3vla-eval's --out)
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

from experiment.plan import Plan
from experiment.steps import write_json_atomic
from experiment.variants import is_baseline

INDEX = "steps.json"
RUNS, EVALS = "runs", "evals"
RUN_LABEL = re.compile(r"^(?P<variant>.+)-seed(?P<seed>\d+)$")  # <variant>-seed<k>; a checkpoint's evaluation adds -step<N>


def run_label(variant: str, seed: int) -> str:
    return f"{variant}-seed{seed}"


def write_index(plan: Plan, out: Path) -> None:
    steps = [
        {"key": s.key, "kind": s.kind, "name": s.name, "folder": s.folder_name, "deps": [plan.steps[d].folder_name for d in s.deps]}
        for s in plan.steps.values()
    ]
    runs = [
        {
            "variant": r.variant,
            "seed": r.seed,
            "train": plan.steps[r.train].folder_name,
            "evals": [{"checkpoint": k, "folder": plan.steps[key].folder_name} for k, key in r.evals.items()],
        }
        for r in plan.runs
    ]
    variants = [v.name for v in plan.spec.variants]
    write_json_atomic(
        out / INDEX,
        {
            "experiment": plan.spec.name,
            "spec": plan.spec.as_dict(),
            "variants": variants,
            "baselines": baselines(plan),
            "steps": steps,
            "runs": runs,
        },
    )
    for run in runs:
        label = run_label(run["variant"], run["seed"])
        link(out / RUNS / label, run["train"])
        for ev in run["evals"]:
            link(out / EVALS / (label if ev["checkpoint"] is None else f"{label}-step{ev['checkpoint']}"), ev["folder"])


def baselines(plan: Plan) -> dict[str, str | None]:
    """Each variant's baseline: the baseline-like variant trained on the same data, if the plan has one."""
    data = {r.variant: r.data for r in plan.runs}
    base = {data[v.name]: v.name for v in plan.spec.variants if is_baseline(v)}
    return {v.name: base.get(data[v.name]) for v in plan.spec.variants}


def linked_runs(out: Path) -> list[tuple[str, int, Path, Path]]:
    """(variant, seed, training folder, final evaluation folder) of every run any `run` of this
    folder planned, whatever the latest plan's --variants and --seeds: the links outlive the index."""
    found = []
    for evaluation in sorted((Path(out) / EVALS).glob("*")):
        training = Path(out) / RUNS / evaluation.name
        if (m := RUN_LABEL.match(evaluation.name)) and training.is_symlink():
            found.append((m["variant"], int(m["seed"]), training.resolve(), evaluation.resolve()))
    return found


def read_index(out: Path) -> dict[str, Any]:
    from cache_schemas.errors import G3VLAError

    path = Path(out) / INDEX
    if not path.is_file():
        raise G3VLAError(f"{out} is not an experiment folder ({INDEX} missing; made by g3vla-experiment run)")
    return json.loads(path.read_text())


def link(path: Path, folder: str) -> None:
    """`path` -> ../<folder>, replaced atomically (a rerun may point it at a new step)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.is_symlink():
        tmp.unlink()
    os.symlink(Path("..") / folder, tmp)
    os.replace(tmp, path)

"""Where a human finds things in an experiment folder, written when a run starts:

steps.json                every step (kind, name, key, folder, the folders it reads), per (variant,
                          seed) its training and evaluation folders, and each variant's baseline
                          (the baseline trained on the same data), of every `run` of this folder
                          that differed from the latest only in its --variants and --seeds (the
                          latest's spec with them); `g3vla-experiment report` reads it
runs/<variant>-seed<k>    symlink to the training run (g3vla-train's --out: metrics.jsonl,
                          loss.png, policy.safetensors, checkpoints/)
evals/<variant>-seed<k>[-step<N>]   symlink to the evaluation (g3vla-eval's --out)
"""

from __future__ import annotations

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
    index = _plan_index(plan)
    if (Path(out) / INDEX).is_file():
        index = _with_earlier(index, read_index(out))
    write_json_atomic(out / INDEX, index)
    for run in index["runs"]:
        label = run_label(run["variant"], run["seed"])
        link(out / RUNS / label, run["train"])
        for ev in run["evals"]:
            link(out / EVALS / (label if ev["checkpoint"] is None else f"{label}-step{ev['checkpoint']}"), ev["folder"])


def _plan_index(plan: Plan) -> dict[str, Any]:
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
    return {
        "experiment": plan.spec.name,
        "spec": plan.spec.as_dict(),
        "variants": [v.name for v in plan.spec.variants],
        "baselines": baselines(plan),
        "steps": steps,
        "runs": runs,
    }


def _with_earlier(index: dict[str, Any], earlier: dict[str, Any]) -> dict[str, Any]:
    """`index` with the runs (and their steps) of the earlier index that it does not plan again,
    when the two are the same experiment but for which variants and seeds run: `run --seed 1` after
    `run --seed 0` reports both seeds. A changed spec (recipe, data, evaluation) starts afresh."""
    if _scope_free(earlier.get("spec", {})) != _scope_free(index["spec"]):
        return index
    planned = {(r["variant"], r["seed"]) for r in index["runs"]}
    variants = [*earlier["variants"], *(v for v in index["variants"] if v not in earlier["variants"])]
    runs = index["runs"] + [r for r in earlier["runs"] if (r["variant"], r["seed"]) not in planned]
    folders = {s["folder"] for s in index["steps"]}
    return {
        **index,
        "variants": variants,
        "baselines": {**earlier.get("baselines", {}), **index["baselines"]},
        "steps": index["steps"] + [s for s in earlier["steps"] if s["folder"] not in folders],
        "runs": sorted(runs, key=lambda r: (variants.index(r["variant"]), r["seed"])),
    }


def _scope_free(spec: dict[str, Any]) -> dict[str, Any]:
    """The spec without what --variants and --seeds change (with_overrides)."""
    evaluation = {k: v for k, v in spec.get("evaluation", {}).items() if k not in ("checkpoint_variants", "withhold_variants")}
    return {**{k: v for k, v in spec.items() if k not in ("variants", "seeds")}, "evaluation": evaluation}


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
    from cache_schemas.errors import G3VLAError, read_json_file

    path = Path(out) / INDEX
    if not path.is_file():
        raise G3VLAError(f"{out} is not an experiment folder ({INDEX} missing; made by g3vla-experiment run)")
    return read_json_file(path, "experiment index")


def link(path: Path, folder: str) -> None:
    """`path` -> ../<folder>, replaced atomically (a rerun may point it at a new step)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.is_symlink():
        tmp.unlink()
    os.symlink(Path("..") / folder, tmp)
    os.replace(tmp, path)

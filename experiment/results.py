"""An experiment's results, from its folder alone (steps.json and the step folders): per variant
the success per task and pooled over all trials of all seeds with 95% Wilson intervals, the rate of
each seed and their spread, the difference to its baseline (the one trained on the same data) with
its interval, unpaired and over matched trials, success at each camera shift and each evaluated
checkpoint, success with cameras withheld beside the same trials with nothing withheld, and the
wall time of every step. Every number but the withheld ones is over the trials that withheld
nothing. Only finished evaluations count (an unfinished one would weigh its tasks unevenly);
variants without one are listed as pending."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

from evaluation.compare import outcomes, paired
from evaluation.protocol import MAX_STEPS
from evaluation.results import read_results, withheld
from evaluation.seeds import SEED_FIELD, seed_rates, tag
from evaluation.stats import newcombe_difference, rate, seed_spread
from evaluation.withhold import in_order, label
from experiment.index import EVALS, RUNS, read_index
from experiment.steps import STEP_FILE, is_done, read_done

DIFFERENCE_METHOD = (
    "Newcombe's hybrid score interval (his method 10, from the two Wilson intervals) for the difference of two "
    "independent proportions, over all trials pooled across tasks and seeds; the variants are evaluated on the same "
    "init states, a pairing it does not use, which makes it wider than a paired interval when outcomes on an init "
    "state tend to agree"
)

PAIRED_METHOD = (
    "Tango's score interval for the difference of paired proportions (Tango 1998, Statistics in Medicine 17:891), "
    "over trials matched on (training seed, suite, task, init state, trial, camera shift, evaluation seed): each variant starts a trial "
    "from the same init state and camera as its baseline, so only the trials where the two disagree move it; seed s's trial k "
    "of the variant pairs with seed s's trial k of the baseline, over all seeds"
)


def summarize(out: Path) -> dict[str, Any]:
    out = Path(out)
    index = read_index(out)
    steps = [_step_status(out, s) for s in index["steps"]]
    variants = [_variant(out, index, name) for name in index["variants"]]
    by_name = {v["name"]: v for v in variants}
    # Folders written before per-data baselines name one baseline for all.
    baselines = index.get("baselines") or {name: index.get("baseline") for name in index["variants"]}
    for v in variants:
        v["baseline"] = baselines.get(v["name"])
        base = by_name.get(v["baseline"]) if v["baseline"] else None
        v["vs_baseline"], v["vs_baseline_paired"], v["vs_baseline_by_shift"], v["vs_baseline_paired_by_shift"] = None, None, {}, {}
        if base and base is not v:
            v["vs_baseline"] = _difference(v["pooled"], base["pooled"])
            v["vs_baseline_paired"] = _paired(v["_records"], base["_records"])
            v["vs_baseline_by_shift"] = {name: _difference(row, base["by_shift"].get(name)) for name, row in v["by_shift"].items()}
            theirs = _by_shift(base["_records"])
            v["vs_baseline_paired_by_shift"] = {name: _paired(rs, theirs.get(name, [])) for name, rs in _by_shift(v["_records"]).items()}
    records = [r for v in variants for r in v.pop("_records")]
    named = [b for b in baselines.values() if b]
    blind = [_blind_control(v) for v in variants if v["blind"] and v["vs_baseline"] is not None]
    return {
        "experiment": index["experiment"],
        "baseline": "baseline" if "baseline" in named else (named[0] if named else None),
        "camera_shifts": _shift_order(records),
        "difference_method": DIFFERENCE_METHOD,
        "paired_method": PAIRED_METHOD,
        "protocol_step_limits": all(r["max_steps"] == MAX_STEPS.get(r["suite"]) for r in records),
        "variants": variants,
        "blind_controls": blind,
        "steps": steps,
        "spec": index["spec"],
    }


def _blind_control(v: dict[str, Any]) -> dict[str, Any]:
    """What a blind variant says about the benchmark: the images matter on it only where the blind
    policy is clearly below its baseline (the paired interval where every trial pairs)."""
    diff = v["vs_baseline_paired"] or v["vs_baseline"]
    return {
        "variant": v["name"],
        "baseline": v["baseline"],
        "pooled": v["pooled"],
        "vs_baseline": diff,
        "images_matter": diff["ci95"][1] < 0,
    }


def _step_status(out: Path, step: dict[str, Any]) -> dict[str, Any]:
    folder = out / step["folder"]
    done = read_done(folder)
    status = "done" if done else "started" if (folder / STEP_FILE).is_file() else "pending"
    return {
        "kind": step["kind"],
        "name": step["name"],
        "folder": step["folder"],
        "status": status,
        "wall_s": done["wall_s"] if done else None,
        "resumed": done["resumed"] if done else None,
    }


def _variant(out: Path, index: dict[str, Any], name: str) -> dict[str, Any]:
    runs = [r for r in index["runs"] if r["variant"] == name]
    per_seed, checkpoints, records, withheld_trials = [], defaultdict(list), [], []
    for run in runs:
        for ev in run["evals"]:
            if not is_done(out / ev["folder"]):
                continue
            found = tag(read_results(out / ev["folder"]), run["seed"])
            seen = [r for r in found if not withheld(r)]
            step = ev["checkpoint"] if ev["checkpoint"] is not None else _total_steps(out / run["train"])
            checkpoints[step] += seen
            if ev["checkpoint"] is None:
                records += seen
                withheld_trials += [r for r in found if withheld(r)]
                per_seed.append(
                    {
                        "seed": run["seed"],
                        **rate(_wins(seen), len(seen)),
                        "eval": f"{EVALS}/{name}-seed{run['seed']}",
                        "eval_wall_s": read_done(out / ev["folder"])["wall_s"],
                    }
                )
    return {
        "name": name,
        "complete": len(per_seed) == len(runs),
        "pooled": rate(_wins(records), len(records)) if records else None,
        "by_shift": {name: rate(_wins(rs), len(rs)) for name, rs in _by_shift(records).items()},
        "tasks": _tasks(records),
        "per_seed": per_seed,
        "over_seeds": seed_spread([s["rate"] for s in per_seed]),
        "checkpoints": [{"step": k, **rate(_wins(rs), len(rs))} for k, rs in sorted(checkpoints.items())],
        "withheld": _withheld(withheld_trials, records),
        "training": [_training(out, name, run) for run in runs],
        "blind": any(_recipe(out / run["train"]).get("blind", False) for run in runs),
        "_records": records,
    }


def _tasks(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    by_task: dict[tuple[str, int], list] = defaultdict(list)
    for r in records:
        by_task[(r["suite"], r["task_id"])].append(r)
    return [{"suite": s, "task_id": t, "task": rs[0]["task"], **rate(_wins(rs), len(rs))} for (s, t), rs in sorted(by_task.items())]


def _training(out: Path, variant: str, run: dict[str, Any]) -> dict[str, Any]:
    from trainer.metrics import read_metrics

    folder = out / run["train"]
    done = read_done(folder)
    metrics = read_metrics(folder / "metrics.jsonl")
    link = f"{RUNS}/{variant}-seed{run['seed']}"
    return {
        "seed": run["seed"],
        "run": link,
        "steps": _total_steps(folder),
        "wall_s": done["wall_s"] if done else None,
        "final_loss": metrics[-1]["loss"] if metrics else None,
        "loss_curve": f"{link}/loss.png" if (folder / "loss.png").is_file() else None,
    }


def _recipe(train_folder: Path) -> dict[str, Any]:
    """The run's recipe, from its step.json ({} before the step first started)."""
    path = train_folder / STEP_FILE
    return json.loads(path.read_text())["options"]["recipe"] if path.is_file() else {}


def _total_steps(train_folder: Path) -> int | None:
    """The run's steps, from its recipe (None before the step first started)."""
    stages = _recipe(train_folder).get("stages")
    return None if stages is None else sum(s["steps"] for s in stages)


def _difference(a: dict[str, Any] | None, b: dict[str, Any] | None) -> dict[str, Any] | None:
    """Newcombe's interval of rate a - rate b (None when either is missing)."""
    if not a or not b:
        return None
    return newcombe_difference(a["successes"], a["trials"], b["successes"], b["trials"])


def _withheld(trials: list[dict[str, Any]], seen: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per set of cameras withheld: the pooled rate, each seed's, and the difference to the same
    policies on the same trials with nothing withheld (paired across the withholding)."""
    groups: dict[tuple[str, ...], list] = defaultdict(list)
    for r in trials:
        groups[withheld(r)].append(r)
    return [
        {
            "withhold": list(w),
            "name": label(w),
            **rate(_wins(groups[w]), len(groups[w])),
            "seeds": seed_rates(groups[w]),
            "vs_nothing_withheld_paired": paired(outcomes(groups[w], (SEED_FIELD,)), outcomes(seen, (SEED_FIELD,))),
        }
        for w in in_order(groups)
    ]


def _paired(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Tango's interval of rate a - rate b over trials matched on what starts them alike, the policy's
    training seed included; None unless every trial of each side has its twin on the other."""
    wins_a, wins_b = outcomes(a, (SEED_FIELD,)), outcomes(b, (SEED_FIELD,))
    if not wins_a or wins_a.keys() != wins_b.keys() or len(wins_a) != len(a) or len(wins_b) != len(b):
        return None
    return paired(wins_a, wins_b)


def _by_shift(records: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """The records by camera shift, in the levels' order, then by name."""
    groups: dict[str, list] = defaultdict(list)
    for r in records:
        groups[r.get("camera_shift", "none")].append(r)
    return {name: groups[name] for name in _shift_order(records)}


def _shift_order(records: list[dict[str, Any]]) -> list[str]:
    from evaluation.report import shift_order

    return shift_order(r.get("camera_shift", "none") for r in records)


def _wins(records: list[dict[str, Any]]) -> int:
    return sum(bool(r["success"]) for r in records)

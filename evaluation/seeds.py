"""One policy trained with several seeds, each seed evaluated into its own folder. Reading them tags
every trial with its seed (SEED_FIELD: the folder's position on the command line, or the training
seed in an experiment), so rates pool over all seeds' trials, each seed's rate and their spread are
reported beside the pooled one, and a comparison pairs trials seed by seed: seed s's trial k of one
policy with seed s's trial k of the other (evaluation/compare.py), never across seeds, whose
policies are different networks."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evaluation.protocol import EvaluationError
from evaluation.results import Trials, read_trials
from evaluation.stats import rate, seed_spread

SEED_FIELD = "_train_seed"  # added when reading, never written to results.jsonl
SPREAD_METHOD = "each seed's rate over its own trials, then their mean and sample standard deviation (n - 1) over the seeds"


def tag(records: list[dict[str, Any]], seed: int) -> list[dict[str, Any]]:
    """The records as trials of the policy trained with `seed`."""
    return [{**r, SEED_FIELD: seed} for r in records]


def read_seeds(folders: Sequence[Path]) -> Trials:
    """The trials of every folder, those of folder s tagged as seed s; lines that are no trial
    records summed. A folder without trials is an error: pooling would drop its seed unseen."""
    records, skipped = [], 0
    for seed, folder in enumerate(folders):
        trials = read_trials(folder)
        if not trials.records:
            raise EvaluationError(
                f"{folder} holds no finished trials ({folder}/results.jsonl)"
                + (f"; {trials.skipped} line(s) are no trial records" if trials.skipped else "")
            )
        records += tag(trials.records, seed)
        skipped += trials.skipped
    return Trials(records, skipped)


def seed_rates(records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Each seed's rate over its trials among `records`, and their spread; None for one seed's trials."""
    by_seed: dict[int, list[bool]] = defaultdict(list)
    for r in records:
        by_seed[r.get(SEED_FIELD, 0)].append(bool(r["success"]))
    if len(by_seed) < 2:
        return None
    per_seed = [{"seed": s, **rate(sum(wins), len(wins))} for s, wins in sorted(by_seed.items())]
    return {"per_seed": per_seed, "spread": seed_spread([p["rate"] for p in per_seed]), "method": SPREAD_METHOD}

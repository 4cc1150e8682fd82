"""Seeds pooled, on hand-made records: `g3vla-eval report` and `compare` given one folder per
training seed give each seed's rate, their mean and standard deviation, the rate over all seeds'
trials, and the paired difference over all seeds' matched trials, where seed s's trial k of A
meets seed s's trial k of B and never another seed's."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

from support.eval_results import results_folder, run_compare, trial_record

from evaluation.stats import paired_difference, wilson


def _seed_folders(tmp_path: Path, name: str, wins: list[int], trials: int = 5) -> str:
    """One folder per seed; seed s's policy wins trials 0 .. wins[s] - 1 of task 0."""
    folders = [results_folder(tmp_path / f"{name}-seed{s}", [trial_record(0, k, k < w) for k in range(trials)]) for s, w in enumerate(wins)]
    return ",".join(map(str, folders))


def test_compare_pairs_seed_by_seed_and_reports_each_seed(tmp_path: Path) -> None:
    """Seed 0: A wins 5 of 5, B 2 (A alone 3); seed 1: A wins 1, B 5 (B alone 4). Over both seeds'
    matched trials that is 3:4 of 10 pairs; pairing trial k across seeds would have made other counts."""
    a, b = _seed_folders(tmp_path, "a", [5, 1]), _seed_folders(tmp_path, "b", [2, 5])
    proc = run_compare(a, b, "--json", "--figure", str(tmp_path / "c.png"))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["all"]["paired"] == paired_difference(3, 4, 10)
    assert (summary["all"]["a"]["successes"], summary["all"]["a"]["trials"], summary["all"]["b"]["successes"]) == (6, 10, 7)
    seed0, seed1 = summary["seeds"]["rows"]
    assert seed0["paired"] == paired_difference(3, 0, 5) and seed1["paired"] == paired_difference(0, 4, 5)
    assert [p["rate"] for p in summary["seeds"]["a"]["per_seed"]] == [1.0, 0.2]
    spread = summary["seeds"]["b"]["spread"]
    assert spread["seeds"] == 2 and spread["mean"] == statistics.fmean([0.4, 1.0]) and spread["sd"] == statistics.stdev([0.4, 1.0])
    assert "training seed" in summary["pair_fields"] and "standard deviation" in summary["seeds"]["method"]
    table = run_compare(a, b, "--figure", str(tmp_path / "c.png")).stdout
    assert "by training seed" in table and "(3:4 of 10)" in table and "60.0% ± 56.6% of 2" in table
    assert (tmp_path / "c.png").stat().st_size > 0


def test_compare_refuses_sides_with_different_numbers_of_seeds(tmp_path: Path) -> None:
    proc = run_compare(_seed_folders(tmp_path, "a", [5, 1]), _seed_folders(tmp_path, "b", [2]))
    assert proc.returncode == 1 and len(proc.stderr.strip().splitlines()) == 1
    assert proc.stderr.startswith("error: A has 2 seed folder(s) and B 1"), proc.stderr


def test_report_pools_seeds_and_gives_each_seeds_rate(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from evaluation.cli import main

    folders = _seed_folders(tmp_path, "a", [5, 1, 3])
    result = CliRunner().invoke(main, ["report", folders, "--json"])
    assert result.exit_code == 0, result.stderr
    summary = json.loads(result.stdout)
    assert (summary["all"]["successes"], summary["all"]["trials"]) == (9, 15) and summary["all"]["ci95"] == list(wilson(9, 15))
    assert [(p["seed"], p["successes"], p["trials"]) for p in summary["seeds"]["per_seed"]] == [(0, 5, 5), (1, 1, 5), (2, 3, 5)]
    assert summary["seeds"]["spread"]["sd"] == statistics.stdev([1.0, 0.2, 0.6])
    assert (tmp_path / "a-seed0" / "report-seeds.png").stat().st_size > 0  # the chart has a point per seed
    table = CliRunner().invoke(main, ["report", folders]).stdout
    assert "over seeds (mean ± sd)" in table and "seed 2 3/5 60.0%" in table
    one = json.loads(CliRunner().invoke(main, ["report", folders.split(",")[0], "--json"]).stdout)
    assert one["seeds"] is None  # one folder is one seed: no spread to report

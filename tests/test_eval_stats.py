"""The statistics of success rates: Wilson's interval of a rate, Newcombe's unpaired and Tango's
paired interval for a difference of rates, checked against published values and against an
independent inversion of the score test; the pairing of trials between two policies (an
experiment's variant and its baseline, `g3vla-eval compare`'s two folders)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize_scalar
from support.eval_results import results_folder, run_compare, trial_record

from evaluation.stats import Z95, newcombe_difference, paired_difference, wilson
from experiment.results import _paired


def test_wilson_interval() -> None:
    lo, hi = wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    assert wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson(0, 0) == (0.0, 1.0)


def test_difference_interval_is_newcombes() -> None:
    """Newcombe (1998), Table II, method 10: 56/70 - 48/80 and 9/10 - 3/10."""
    assert [round(x, 4) for x in newcombe_difference(56, 70, 48, 80)["ci95"]] == [0.0524, 0.3339]
    assert [round(x, 4) for x in newcombe_difference(9, 10, 3, 10)["ci95"]] == [0.1705, 0.809]


def test_paired_interval_is_tangos_on_the_published_example() -> None:
    """Fagerland, Lydersen and Laake (2014), Statistics in Medicine 33:2850, the airway
    hyper-responsiveness pairs of Bentur et al. (n11 1, n12 1, n21 7, n22 12): Tango's asymptotic
    score interval for p1 - p2 = -0.286 is -0.517 to -0.026."""
    r = paired_difference(1, 7, 21)
    assert round(r["difference"], 3) == -0.286 and [round(x, 3) for x in r["ci95"]] == [-0.517, -0.026]


def _restricted_score(only_a: int, only_b: int, pairs: int, delta: float) -> float:
    """Tango's statistic at delta with the restricted likelihood maximised numerically (not the
    closed-form root the code uses)."""
    rest = pairs - only_a - only_b

    def nll(q: float) -> float:  # q: the probability that b alone succeeds, given p_a - p_b = delta
        cells = ((only_a, q + delta), (only_b, q), (rest, 1 - 2 * q - delta))
        return -sum(k * math.log(max(p, 1e-300)) for k, p in cells if k)

    q = minimize_scalar(nll, bounds=(max(0.0, -delta), (1 - delta) / 2), method="bounded", options={"xatol": 1e-13}).x
    return (only_a - only_b - pairs * delta) / math.sqrt(pairs * (2 * q + delta - delta * delta))


@pytest.mark.parametrize(
    ("only_a", "only_b", "pairs"), [(3, 8, 30), (0, 0, 30), (5, 0, 30), (0, 7, 30), (10, 10, 30), (12, 3, 150), (29, 0, 30)]
)
def test_paired_interval_ends_are_where_the_score_test_turns(only_a: int, only_b: int, pairs: int) -> None:
    r = paired_difference(only_a, only_b, pairs)
    lower, upper = r["ci95"]
    assert -1 <= lower <= r["difference"] <= upper <= 1
    for end, z in ((lower, Z95), (upper, -Z95)):
        if abs(end) < 1:
            assert _restricted_score(only_a, only_b, pairs, end) == pytest.approx(z, abs=1e-4)
    # and every difference inside is accepted, every one outside refused (the statistic is monotone)
    for delta in np.linspace(-0.995, 0.995, 199):
        inside = lower + 1e-6 < delta < upper - 1e-6
        outside = delta < lower - 1e-6 or delta > upper + 1e-6
        score = abs(_restricted_score(only_a, only_b, pairs, float(delta)))
        assert (score < Z95) if inside else (score > Z95) if outside else True, delta


def test_paired_interval_excludes_zero_exactly_when_mcnemar_rejects() -> None:
    for pairs in (10, 30, 150):
        for only_a in range(0, pairs + 1, max(1, pairs // 15)):
            for only_b in range(0, pairs - only_a + 1, max(1, pairs // 15)):
                lower, upper = paired_difference(only_a, only_b, pairs)["ci95"]
                mcnemar = abs(only_a - only_b) / math.sqrt(only_a + only_b) if only_a + only_b else 0.0
                if abs(mcnemar - Z95) > 1e-6:
                    assert (not lower <= 0 <= upper) == (mcnemar > Z95), (only_a, only_b, pairs)


def test_paired_interval_is_narrower_than_unpaired_when_outcomes_agree() -> None:
    """30 trials, 24 won by both, 3 by the variant alone, 0 by the baseline alone (27/30 vs 24/30)."""
    paired, unpaired = paired_difference(3, 0, 30)["ci95"], newcombe_difference(27, 30, 24, 30)["ci95"]
    assert paired[1] - paired[0] < 0.8 * (unpaired[1] - unpaired[0]) and paired[0] > unpaired[0]
    with pytest.raises(ValueError, match="paired counts"):
        paired_difference(20, 20, 30)


def _trial(task: int, trial: int, success: bool, shift: str = "none", seed: int = 0) -> dict:
    return {
        "_train_seed": seed,
        "suite": "libero_object",
        "task_id": task,
        "init_state": trial,
        "trial": trial,
        "camera_shift": shift,
        "seed": 7,
        "success": success,
    }


def test_trials_pair_on_what_starts_them_alike() -> None:
    ours = [_trial(0, 0, True), _trial(0, 1, True), _trial(0, 2, False), _trial(1, 0, False)]
    theirs = [_trial(0, 0, True), _trial(0, 1, False), _trial(0, 2, False), _trial(1, 0, True)]
    r = _paired(ours, theirs)
    assert (r["only_a"], r["only_b"], r["pairs"]) == (1, 1, 4) and r["difference"] == 0
    assert _paired(ours, theirs[::-1]) == r  # by identity, not by order
    assert _paired(ours, theirs[:3]) is None  # a trial without its twin
    assert _paired(ours, [*theirs[:3], _trial(1, 0, True, shift="small")]) is None  # the same trial at another camera
    assert _paired(ours, [*theirs[:3], _trial(1, 0, True, seed=1)]) is None  # another training seed's policy
    assert _paired([], []) is None


def test_compare_pairs_two_folders_trial_by_trial(tmp_path: Path) -> None:
    """At `none` A wins trials 0-7 and B trials 0-4 and 8 (A alone 3, B alone 1 of 10); at `small`
    both win trials 0-5, and B lacks trial 9 (unmatched, counted only unpaired)."""
    a = [trial_record(0, k, k < 8) for k in range(10)] + [trial_record(0, k, k < 6, "small") for k in range(10)]
    b = [trial_record(0, k, k < 5 or k == 8) for k in range(10)] + [trial_record(0, k, k < 6, "small") for k in range(9)]
    folder_a, folder_b = results_folder(tmp_path / "full", a), results_folder(tmp_path / "baseline", b)
    proc = run_compare(str(folder_a), str(folder_b), "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    none, small = summary["camera_shifts"]
    assert (none["name"], small["name"]) == ("none", "small")
    assert none["paired"] == paired_difference(3, 1, 10) and none["unmatched"] == [0, 0]
    assert none["unpaired"] == newcombe_difference(8, 10, 6, 10)
    assert (small["paired"]["only_a"], small["paired"]["only_b"], small["paired"]["pairs"]) == (0, 0, 9) and small["unmatched"] == [1, 0]
    assert small["unpaired"] == newcombe_difference(6, 10, 6, 9)
    assert (
        summary["all"]["paired"] == paired_difference(3, 1, 19)
        and summary["all"]["a"]["trials"] == 20
        and summary["all"]["b"]["trials"] == 19
    )
    assert (folder_a / "compare-baseline.png").is_file()
    table = run_compare(str(folder_a), str(folder_b)).stdout
    assert "(3:1 of 10)" in table and "1 trial(s) of A and 0 of B have no twin" in table


def test_compare_pairs_only_trials_that_start_alike(tmp_path: Path) -> None:
    """Another evaluation seed draws other cameras and noise: nothing pairs, the unpaired interval stays."""
    folder_a = results_folder(tmp_path / "a", [trial_record(0, k, True) for k in range(5)])
    folder_b = results_folder(tmp_path / "b", [trial_record(0, k, k < 2, seed=8) for k in range(5)])
    summary = json.loads(run_compare(str(folder_a), str(folder_b), "--json", "--figure", str(tmp_path / "figures" / "c.png")).stdout)
    assert summary["all"]["paired"] is None and summary["all"]["unmatched"] == [5, 5]
    assert summary["all"]["unpaired"] == newcombe_difference(5, 5, 2, 5) and (tmp_path / "figures" / "c.png").is_file()


def test_compare_of_a_folder_without_trials_is_one_error_line(tmp_path: Path) -> None:
    folder_a = results_folder(tmp_path / "a", [trial_record(0, 0, True)])
    proc = run_compare(str(folder_a), str(tmp_path / "missing"))
    assert proc.returncode == 1 and proc.stderr.startswith("error: ") and len(proc.stderr.strip().splitlines()) == 1
    assert "missing holds no finished trials" in proc.stderr and not list(folder_a.glob("*.png"))


def test_compare_twins_only_rates_both_sides_over_the_same_trials(tmp_path: Path) -> None:
    """A ran init states 0-9 (wins 0-7), B only 0-4 (wins 0-1): --twins-only rates A over 0-4 (5/5),
    not 8/10, and an evaluation with no twin at all is one error line."""
    folder_a = results_folder(tmp_path / "a", [trial_record(0, k, k < 8) for k in range(10)])
    folder_b = results_folder(tmp_path / "b", [trial_record(0, k, k < 2) for k in range(5)])
    everything = json.loads(run_compare(str(folder_a), str(folder_b), "--json").stdout)["all"]
    assert everything["a"]["trials"] == 10 and everything["unmatched"] == [5, 0]
    twins = json.loads(run_compare(str(folder_a), str(folder_b), "--json", "--twins-only").stdout)["all"]
    assert (twins["a"]["successes"], twins["a"]["trials"], twins["b"]["trials"], twins["unmatched"]) == (5, 5, 5, [0, 0])
    assert twins["unpaired"] == newcombe_difference(5, 5, 2, 5) and twins["paired"] == paired_difference(3, 0, 5)
    other_seed = results_folder(tmp_path / "c", [trial_record(0, k, True, seed=8) for k in range(5)])
    proc = run_compare(str(folder_a), str(other_seed), "--twins-only")
    assert proc.returncode == 1 and proc.stderr.startswith("error: no trial of ") and len(proc.stderr.strip().splitlines()) == 1

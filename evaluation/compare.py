"""`g3vla-eval compare A B`: policy A against policy B from their evaluation folders, at each camera
shift, per task and over all trials: each side's rate with its Wilson interval, the difference
A - B over the trials both ran alike (Tango's paired interval) and over all of each side's trials
(Newcombe's), as a table, JSON or a two-panel PNG (success against shift, difference against
shift). Trials pair when they start alike: the same suite, task, init state, trial index, camera
shift and evaluation seed; the same seed draws the same camera, so a pair saw the same scene.
`twins_only` keeps only the trials that pair, so both rates are over the same trials when one side
ran more (more init states, more shifts) than the other."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from evaluation.protocol import EvaluationError
from evaluation.plotting import interval_errors, pyplot, save
from evaluation.report import shift_order
from evaluation.results import read_trials
from evaluation.stats import newcombe_difference, paired_difference, rate

PAIR_FIELDS = ("suite", "task_id", "init_state", "trial", "camera_shift", "seed")
PAIRED_METHOD = "Tango's score interval for the difference of paired proportions (Tango 1998, Statistics in Medicine 17:891)"
UNPAIRED_METHOD = "Newcombe's hybrid score interval for the difference of independent proportions (Newcombe 1998, method 10)"


def start(record: dict[str, Any], extra: tuple[str, ...] = ()) -> tuple:
    """What starts a trial: the fields `extra`, then PAIR_FIELDS."""
    defaults = {"camera_shift": "none"}  # results written before camera shifts ran at the fixed camera
    return tuple(record.get(k, defaults.get(k)) for k in (*extra, *PAIR_FIELDS))


def outcomes(records: list[dict[str, Any]], extra: tuple[str, ...] = ()) -> dict[tuple, bool]:
    """Each trial's success by what starts it."""
    return {start(r, extra): bool(r["success"]) for r in records}


def paired(wins_a: dict[tuple, bool], wins_b: dict[tuple, bool]) -> dict[str, Any] | None:
    """Tango's interval of rate a - rate b over the trials in both (None when none is)."""
    both = wins_a.keys() & wins_b.keys()
    if not both:
        return None
    only_a = sum(wins_a[k] and not wins_b[k] for k in both)
    return paired_difference(only_a, sum(wins_b[k] and not wins_a[k] for k in both), len(both))


def _wins(records: list[dict[str, Any]]) -> int:
    return sum(bool(r["success"]) for r in records)


def _row(name: str, a: list[dict[str, Any]], b: list[dict[str, Any]]) -> dict[str, Any]:
    wins_a, wins_b = outcomes(a), outcomes(b)
    both = len(wins_a.keys() & wins_b.keys())
    return {"name": name, "a": rate(_wins(a), len(a)) if a else None, "b": rate(_wins(b), len(b)) if b else None,
            "paired": paired(wins_a, wins_b), "unmatched": [len(a) - both, len(b) - both],
            "unpaired": newcombe_difference(_wins(a), len(a), _wins(b), len(b)) if a and b else None}


def _shift(record: dict[str, Any]) -> str:
    return record.get("camera_shift", "none")


def _task(record: dict[str, Any]) -> tuple[str, int]:
    return (record["suite"], record["task_id"])


def _by(records: list[dict[str, Any]], key: Callable[[dict[str, Any]], Any]) -> dict[Any, list[dict[str, Any]]]:
    groups: dict[Any, list] = defaultdict(list)
    for r in records:
        groups[key(r)].append(r)
    return groups


def _read(folder: Path) -> list[dict[str, Any]]:
    trials = read_trials(folder)
    if not trials.records:
        raise EvaluationError(f"{folder} holds no finished trials ({folder}/results.jsonl)")
    return trials.records


def _twins(records: list[dict[str, Any]], other: list[dict[str, Any]]) -> list[dict[str, Any]]:
    starts = {start(r) for r in other}
    return [r for r in records if start(r) in starts]


def compare(folder_a: Path, folder_b: Path, twins_only: bool = False) -> dict[str, Any]:
    """Rows by camera shift (when either folder ran several), by task and over all trials."""
    a, b = _read(Path(folder_a)), _read(Path(folder_b))
    if twins_only:
        a, b = _twins(a, b), _twins(b, a)
        if not a:
            raise EvaluationError(f"no trial of {folder_a} has a twin in {folder_b} (the same {', '.join(PAIR_FIELDS)})")
    shifts = shift_order(_shift(r) for r in a + b)
    shift_a, shift_b, task_a, task_b = _by(a, _shift), _by(b, _shift), _by(a, _task), _by(b, _task)
    tasks = sorted(task_a.keys() | task_b.keys())
    return {
        "a": str(folder_a), "b": str(folder_b), "a_name": Path(folder_a).name, "b_name": Path(folder_b).name,
        "paired_method": PAIRED_METHOD, "unpaired_method": UNPAIRED_METHOD, "pair_fields": list(PAIR_FIELDS), "twins_only": twins_only,
        "camera_shifts": [_row(name, shift_a[name], shift_b[name]) for name in shifts] if len(shifts) > 1 else [],
        "tasks": [_row(f"{s} task {t}", task_a[(s, t)], task_b[(s, t)]) for s, t in tasks],
        "all": _row("all trials", a, b),
    }


def _rate(r: dict[str, Any] | None) -> str:
    return "-" if r is None else f"{r['successes']}/{r['trials']} {r['rate']:.1%} [{r['ci95'][0]:.1%}, {r['ci95'][1]:.1%}]"


def _difference(d: dict[str, Any] | None) -> str:
    return "-" if d is None else f"{d['difference']:+.1%} [{d['ci95'][0]:+.1%}, {d['ci95'][1]:+.1%}]"


def format_table(summary: dict[str, Any]) -> str:
    """One line per shift, task and all trials; (k:m of n): of n paired trials, A alone won k, B alone m."""
    a, b = summary["a_name"], summary["b_name"]
    head = f"{'':28s} {a[:30]:>30s} {b[:30]:>30s} {'A - B paired (k:m of n)':>38s} {'A - B unpaired':>22s}"
    lines = [f"A = {summary['a']}", f"B = {summary['b']}", "", head]
    for title, rows in (("by camera shift", summary["camera_shifts"]), ("by task", summary["tasks"]), ("", [summary["all"]])):
        if title and rows:
            lines.append(title + ":")
        for r in rows:
            p = r["paired"]
            pair = "-" if p is None else f"{_difference(p)} ({p['only_a']}:{p['only_b']} of {p['pairs']})"
            lines.append(f"{'  ' * bool(title) + r['name']:28.28s} {_rate(r['a']):>30s} {_rate(r['b']):>30s} {pair:>38s} {_difference(r['unpaired']):>22s}")
    unmatched = summary["all"]["unmatched"]
    if any(unmatched):
        lines.append(f"note: {unmatched[0]} trial(s) of A and {unmatched[1]} of B have no twin on the other side; they count only in the unpaired interval")
    over = "the twin trials only (--twins-only)" if summary["twins_only"] else "all trials of each side"
    lines += ["", f"paired: {summary['paired_method']}, over trials matched on {', '.join(summary['pair_fields'])}",
              f"unpaired: {summary['unpaired_method']}, over {over}"]
    return "\n".join(lines)


def plot(summary: dict[str, Any], path: Path) -> Path:
    """Success of A and B at each camera shift (or task, when the folders ran one shift) with Wilson
    intervals, and beside it A - B there, paired where the trials pair and unpaired elsewhere."""
    plt = pyplot()
    rows = summary["camera_shifts"] or summary["tasks"]
    names = [r["name"] for r in rows]
    fig, (success, difference) = plt.subplots(1, 2, figsize=(2 * max(5.0, 0.9 * len(rows) + 2), 4.2))
    for i, (side, label) in enumerate((("a", summary["a_name"]), ("b", summary["b_name"]))):
        at = [k for k, r in enumerate(rows) if r[side] is not None]
        shown = [rows[k][side] for k in at]
        success.errorbar([k + (i - 0.5) * 0.15 for k in at], [s["rate"] for s in shown], yerr=interval_errors(shown), capsize=3, marker="o",
                         color=f"C{i}", label=label)
    diffs = [r["paired"] or r["unpaired"] for r in rows]
    at = [k for k, d in enumerate(diffs) if d is not None]
    shown = [diffs[k] for k in at]
    difference.errorbar(at, [d["difference"] for d in shown], capsize=3, marker="o", color="C2",
                        yerr=interval_errors(shown, "difference"),
                        label=f"{summary['a_name']} - {summary['b_name']}")
    difference.axhline(0.0, color="black", linewidth=0.8)
    success.set_ylim(0, 1.05)
    success.set_ylabel("success rate (95% Wilson interval)")
    difference.set_ylabel("difference in success (95%, paired where trials pair)")
    axis = "camera shift at evaluation" if summary["camera_shifts"] else "task"
    for ax in (success, difference):
        ax.set_xticks(range(len(rows)), names, fontsize=8)
        ax.set_xlabel(axis)
        ax.legend(fontsize=8)
    success.set_title("success")
    difference.set_title("difference A - B over the same trials")
    return save(fig, path)

"""`g3vla-eval compare A B`: policy A against policy B from their evaluation folders, at each camera
shift, each withholding, per task and over all trials (the rows but those by withholding over the trials
with nothing withheld, where a side ran any): each side's rate with its Wilson interval,
the difference A - B over the trials both ran alike (Tango's paired interval) and over all of each
side's trials (Newcombe's), as a table, JSON or a PNG (success and difference against shift or task,
and with several seeds each seed's rates). Trials pair when they start alike: the same training seed,
suite, task, init state, trial index, camera shift, evaluation seed and withheld cameras; the same
seed draws the same camera, so a pair saw the same scene. A side may be several folders, one per
training seed (evaluation/seeds.py): folder s of A pairs with folder s of B, so the paired interval
is over all seeds' matched trials and never pairs two seeds' policies. `withheld_a` / `withheld_b`
keep one withholding of each side and pair across it: the same trials with and without a camera
(A against itself, say). `twins_only` keeps only the trials that pair, so both rates are over the
same trials when one side ran more (more init states, more shifts) than the other."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from evaluation.plotting import interval_errors, pyplot, save
from evaluation.protocol import EvaluationError
from evaluation.report import shift_order
from evaluation.results import withheld
from evaluation.seeds import SEED_FIELD, SPREAD_METHOD, read_seeds, seed_rates
from evaluation.stats import newcombe_difference, paired_difference, rate
from evaluation.withhold import Withhold, in_order, label
from libero_sim.placements import BENCHMARK

PAIR_FIELDS = ("suite", "task_id", "init_state", "trial", "camera_shift", "seed", "placements")
WITHHOLD = "withhold"  # a pair field unless the comparison is across withholdings
PAIRED_METHOD = "Tango's score interval for the difference of paired proportions (Tango 1998, Statistics in Medicine 17:891)"
UNPAIRED_METHOD = "Newcombe's hybrid score interval for the difference of independent proportions (Newcombe 1998, method 10)"


def start(record: dict[str, Any], extra: tuple[str, ...] = ()) -> tuple:
    """What starts a trial: the fields `extra` (the training seed, the withheld cameras), then PAIR_FIELDS."""
    # Results written before camera shifts ran at the fixed camera, and before placements from the init states.
    defaults = {"camera_shift": "none", "placements": BENCHMARK}
    return tuple(withheld(record) if k == WITHHOLD else record.get(k, defaults.get(k)) for k in (*extra, *PAIR_FIELDS))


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


def _row(name: str, a: list[dict[str, Any]], b: list[dict[str, Any]], extra: tuple[str, ...]) -> dict[str, Any]:
    wins_a, wins_b = outcomes(a, extra), outcomes(b, extra)
    both = len(wins_a.keys() & wins_b.keys())
    return {
        "name": name,
        "a": rate(_wins(a), len(a)) if a else None,
        "b": rate(_wins(b), len(b)) if b else None,
        "paired": paired(wins_a, wins_b),
        "unmatched": [len(a) - both, len(b) - both],
        "unpaired": newcombe_difference(_wins(a), len(a), _wins(b), len(b)) if a and b else None,
    }


def _shift(record: dict[str, Any]) -> str:
    return record.get("camera_shift", "none")


def _task(record: dict[str, Any]) -> tuple[str, int]:
    return (record["suite"], record["task_id"])


def _seed(record: dict[str, Any]) -> int:
    return record[SEED_FIELD]


def _by(records: list[dict[str, Any]], key: Callable[[dict[str, Any]], Any]) -> dict[Any, list[dict[str, Any]]]:
    groups: dict[Any, list] = defaultdict(list)
    for r in records:
        groups[key(r)].append(r)
    return groups


def _twins(records: list[dict[str, Any]], other: list[dict[str, Any]], extra: tuple[str, ...]) -> list[dict[str, Any]]:
    starts = {start(r, extra) for r in other}
    return [r for r in records if start(r, extra) in starts]


def _only(records: list[dict[str, Any]], withhold: Withhold, side: str) -> list[dict[str, Any]]:
    kept = [r for r in records if withheld(r) == withhold]
    if not kept:
        raise EvaluationError(f"{side} holds no trials with {label(withhold)} withheld")
    return kept


def _name(folders: Sequence[Path], withhold: Withhold | None) -> str:
    name = ",".join(Path(f).name for f in folders)
    return name if withhold is None else f"{name} (withheld: {label(withhold)})"


def compare(
    folders_a: Sequence[Path],
    folders_b: Sequence[Path],
    twins_only: bool = False,
    withheld_a: Withhold | None = None,
    withheld_b: Withhold | None = None,
) -> dict[str, Any]:
    """Rows by camera shift and by withholding (when either side ran several), by task, over all
    trials and, with several seed folders a side, by seed. Given `withheld_a` or `withheld_b`, each
    side keeps the trials of its withholding (default: nothing withheld) and pairs across them."""
    folders_a, folders_b = [Path(f) for f in folders_a], [Path(f) for f in folders_b]
    if len(folders_a) != len(folders_b):
        raise EvaluationError(
            f"A has {len(folders_a)} seed folder(s) and B {len(folders_b)}: seed s of A pairs with seed s of B, so give as many of each"
        )
    a, b = read_seeds(folders_a).records, read_seeds(folders_b).records
    across = withheld_a is not None or withheld_b is not None
    if across:
        withheld_a, withheld_b = withheld_a or (), withheld_b or ()
        a, b = _only(a, withheld_a, ", ".join(map(str, folders_a))), _only(b, withheld_b, ", ".join(map(str, folders_b)))
    extra = (SEED_FIELD,) if across else (SEED_FIELD, WITHHOLD)
    pair_fields = ["training seed", *PAIR_FIELDS, *([] if across else [WITHHOLD])]
    if twins_only:
        a, b = _twins(a, b, extra), _twins(b, a, extra)
        if not a:
            raise EvaluationError(
                f"no trial of {', '.join(map(str, folders_a))} has a twin in {', '.join(map(str, folders_b))} "
                f"(the same {', '.join(pair_fields)})"
            )
    withholds = in_order(withheld(r) for r in a + b)
    by_withheld = (_by(a, withheld), _by(b, withheld))
    # A rate by shift, task or seed is of one withholding (nothing withheld, where a side ran it), not
    # of a mixture whose make-up is set by how many withheld trials each side happened to run.
    if not across:
        a, b = by_withheld[0][withholds[0]], by_withheld[1][withholds[0]]
    shifts = shift_order(_shift(r) for r in a + b)
    groups = {name: (_by(a, key), _by(b, key)) for name, key in (("shift", _shift), ("task", _task), ("seed", _seed))}
    groups["withheld"] = by_withheld

    def rows(group: str, keys: list, name: Callable[[Any], str]) -> list[dict[str, Any]]:
        mine, theirs = groups[group]
        return [_row(name(k), mine[k], theirs[k], extra) for k in keys]

    seeds = len(folders_a)
    return {
        "a": ", ".join(map(str, folders_a)),
        "b": ", ".join(map(str, folders_b)),
        "a_name": _name(folders_a, withheld_a),
        "b_name": _name(folders_b, withheld_b),
        "paired_method": PAIRED_METHOD,
        "unpaired_method": UNPAIRED_METHOD,
        "pair_fields": pair_fields,
        "twins_only": twins_only,
        "rows_withheld": None if across else label(withholds[0]),
        "camera_shifts": rows("shift", shifts, str) if len(shifts) > 1 else [],
        "withheld": rows("withheld", withholds, label) if len(withholds) > 1 and not across else [],
        "tasks": rows("task", sorted(groups["task"][0].keys() | groups["task"][1].keys()), lambda t: f"{t[0]} task {t[1]}"),
        "all": _row("all trials", a, b, extra),
        "seeds": None
        if seeds < 2
        else {
            "rows": rows("seed", list(range(seeds)), lambda s: f"seed {s}"),
            "a": seed_rates(a),
            "b": seed_rates(b),
            "method": SPREAD_METHOD,
        },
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
    seeds = summary["seeds"]
    sections = (
        ("by camera shift", summary["camera_shifts"]),
        ("by withheld cameras", summary["withheld"]),
        ("by task", summary["tasks"]),
        ("by training seed (folder position)", seeds["rows"] if seeds else []),
        ("", [summary["all"]]),
    )
    for title, rows in sections:
        if title and rows:
            lines.append(title + ":")
        for r in rows:
            p = r["paired"]
            pair = "-" if p is None else f"{_difference(p)} ({p['only_a']}:{p['only_b']} of {p['pairs']})"
            lines.append(
                f"{'  ' * bool(title) + r['name']:28.28s} {_rate(r['a']):>30s} {_rate(r['b']):>30s} "
                f"{pair:>38s} {_difference(r['unpaired']):>22s}"
            )
    if seeds:
        a_sd, b_sd = (
            "-" if d is None else f"{d['spread']['mean']:.1%} ± {d['spread']['sd']:.1%} of {d['spread']['seeds']}"
            for d in (seeds["a"], seeds["b"])
        )
        lines.append(f"{'over seeds (mean ± sd)':28s} {a_sd:>30s} {b_sd:>30s}")
    unmatched = summary["all"]["unmatched"]
    if any(unmatched):
        lines.append(
            f"note: {unmatched[0]} trial(s) of A and {unmatched[1]} of B have no twin on the other side; "
            "they count only in the unpaired interval"
        )
    over = "the twin trials only (--twins-only)" if summary["twins_only"] else "all trials of each side"
    lines += [
        "",
        f"paired: {summary['paired_method']}, over trials matched on {', '.join(summary['pair_fields'])}",
        f"unpaired: {summary['unpaired_method']}, over {over}",
    ]
    if summary["withheld"]:
        lines.append(f"rows but those by withheld cameras: the trials with {summary['rows_withheld']} withheld")
    if seeds:
        lines.append(f"over seeds: {seeds['method']}; the rates and intervals above pool all seeds' trials")
    return "\n".join(lines)


def plot(summary: dict[str, Any], path: Path) -> Path:
    """Success of A and B at each camera shift (or withholding, or task, when the folders ran one
    shift) with Wilson intervals, and beside it A - B there, paired where the trials pair and
    unpaired elsewhere; with several seeds, a third panel with one point per seed and side."""
    plt = pyplot()
    rows = summary["camera_shifts"] or summary["withheld"] or summary["tasks"]
    names = [r["name"] for r in rows]
    seeds = summary["seeds"]
    panels = 3 if seeds else 2
    fig, axes = plt.subplots(1, panels, figsize=(panels * max(5.0, 0.9 * len(rows) + 2), 4.2))
    success, difference = axes[0], axes[1]
    for i, (side, label_) in enumerate((("a", summary["a_name"]), ("b", summary["b_name"]))):
        _points(success, rows, side, i, label_)
    diffs = [r["paired"] or r["unpaired"] for r in rows]
    at = [k for k, d in enumerate(diffs) if d is not None]
    shown = [diffs[k] for k in at]
    difference.errorbar(
        at,
        [d["difference"] for d in shown],
        capsize=3,
        marker="o",
        color="C2",
        yerr=interval_errors(shown, "difference"),
        label=f"{summary['a_name']} - {summary['b_name']}",
    )
    difference.axhline(0.0, color="black", linewidth=0.8)
    success.set_ylim(0, 1.05)
    success.set_ylabel("success rate (95% Wilson interval)")
    difference.set_ylabel("difference in success (95%, paired where trials pair)")
    axis = "camera shift at evaluation" if summary["camera_shifts"] else "withheld cameras" if summary["withheld"] else "task"
    for ax in (success, difference):
        ax.set_xticks(range(len(rows)), names, fontsize=8)
        ax.set_xlabel(axis)
        ax.legend(fontsize=8)
    success.set_title("success")
    difference.set_title("difference A - B over the same trials")
    if seeds:
        per_seed = axes[2]
        for i, (side, label_) in enumerate((("a", summary["a_name"]), ("b", summary["b_name"]))):
            _points(per_seed, seeds["rows"], side, i, label_, linestyle="none")  # seeds are no sequence
            per_seed.axhline(summary["all"][side]["rate"], color=f"C{i}", linestyle="--", linewidth=1)
        per_seed.set_xticks(range(len(seeds["rows"])), [r["name"] for r in seeds["rows"]], fontsize=8)
        per_seed.set_ylim(0, 1.05)
        per_seed.set_xlabel("training seed (dashed: pooled over seeds)")
        per_seed.set_title("one point per seed")
        per_seed.legend(fontsize=8)
    return save(fig, path)


def _points(ax: Any, rows: list[dict[str, Any]], side: str, i: int, label_: str, linestyle: str = "-") -> None:
    """One side's rate at each row with its Wilson interval, beside the other side's."""
    at = [k for k, r in enumerate(rows) if r[side] is not None]
    shown = [rows[k][side] for k in at]
    ax.errorbar(
        [k + (i - 0.5) * 0.15 for k in at],
        [s["rate"] for s in shown],
        yerr=interval_errors(shown),
        capsize=3,
        marker="o",
        color=f"C{i}",
        label=label_,
        linestyle=linestyle,
    )

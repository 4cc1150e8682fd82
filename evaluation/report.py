"""`g3vla-eval report`: successes / trials, rate and 95% Wilson interval per task, per suite,
pooled over all trials and as the macro average of the suites (the paper's headline number), as a
table, a PNG bar chart, or JSON. A folder holding trials at several camera shifts is reported per
shift, and its chart is success against shift; one holding trials with cameras withheld is reported
per withholding (`withheld`), one line per withholding in the chart. Several folders, one per
training seed of the same policy, are pooled: every rate is over all seeds' trials, and beside it
each seed's rate with their mean and standard deviation (evaluation/seeds.py), one point per seed
in the chart."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from evaluation import protocol
from evaluation.plotting import interval_errors, pyplot, save, seed_points
from evaluation.results import withheld
from evaluation.seeds import read_seeds, seed_rates
from evaluation.stats import rate
from evaluation.withhold import in_order, label
from libero_sim.camera_shift import LEVELS

LEVEL_ORDER = {name: i for i, name in enumerate(LEVELS)}


def shift_order(names: Iterable[str]) -> list[str]:
    """Camera shift names in the levels' order, then the others by name."""
    return sorted(set(names), key=lambda name: (LEVEL_ORDER.get(name, len(LEVEL_ORDER)), name))


def _row(name: str, records: list[dict[str, Any]]) -> dict[str, Any]:
    successes = sum(r["success"] for r in records)  # booleans (results.TrialRecord)
    return {"name": name, **rate(successes, len(records)), "errors": sum(r.get("error") is not None for r in records)}


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per task, per suite, pooled and macro rows of a run's records, and each seed's rate when
    they are several seeds' trials (None for one)."""
    by_task: dict[tuple[str, int], list] = defaultdict(list)
    for r in records:
        by_task[(r["suite"], r["task_id"])].append(r)
    tasks = []
    for (suite, task_id), rs in sorted(by_task.items()):
        tasks.append({**_row(f"{suite} task {task_id}", rs), "suite": suite, "task_id": task_id, "task": rs[0]["task"]})
    suites = [{**_row(s, [r for r in records if r["suite"] == s]), "suite": s} for s in sorted({r["suite"] for r in records})]
    overridden = sorted({r["suite"] for r in records if r["max_steps"] != protocol.MAX_STEPS.get(r["suite"])})
    return {
        "tasks": tasks,
        "suites": suites,
        "all": _row("all trials", records),
        "macro_rate": sum(s["rate"] for s in suites) / len(suites) if suites else 0.0,
        "protocol_step_limits": not overridden,  # False: a smoke run with --max-steps, not the paper's protocol
        "seeds": seed_rates(records),
    }


def load_summary(*folders: Path) -> dict[str, Any]:
    """The summary of the folders' trials (several folders: one per training seed, pooled); with
    several withholdings, one summary per withholding under `withheld` (nothing withheld first);
    within one, at several camera shifts, one summary per shift under `camera_shifts` (in the
    levels' order, then by name) beside the rows of all its trials."""
    trials = read_seeds(folders)
    by_withheld: dict[tuple[str, ...], list] = defaultdict(list)
    for r in trials.records:
        by_withheld[withheld(r)].append(r)
    order = in_order(by_withheld)
    if len(order) == 1:
        summary = {**_shift_summary(trials.records), "withhold": list(order[0])}
    else:
        summary = {"withheld": {label(w): {**_shift_summary(by_withheld[w]), "withhold": list(w)} for w in order}}
    return {**summary, "folders": [str(f) for f in folders], "skipped_lines": trials.skipped}


def _shift_summary(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The summary of one withholding's trials, per camera shift when they ran at several."""
    by_shift: dict[str, list] = defaultdict(list)
    for r in records:
        by_shift[r.get("camera_shift", "none")].append(r)
    if len(by_shift) == 1:
        return {**summarize(records), "camera_shift": next(iter(by_shift))}
    order = shift_order(by_shift)
    return {
        "camera_shifts": {name: {**summarize(by_shift[name]), "camera_shift": name} for name in order},
        "all": _row("all trials", records),
        "seeds": seed_rates(records),
    }


def format_table(summary: dict[str, Any]) -> str:
    if "withheld" in summary:
        blocks = [f"withheld {name}:\n{_shifts_table(s)}" for name, s in summary["withheld"].items()]
        blocks.append("\n".join(["by withheld cameras:", *(_line({**s["all"], "name": name}) for name, s in summary["withheld"].items())]))
    else:
        blocks = [_shifts_table(summary)]
    if len(summary.get("folders", [])) > 1:
        blocks.append("\n".join(f"seed {k}: {folder}" for k, folder in enumerate(summary["folders"])))
    if summary.get("skipped_lines"):
        blocks.append(f"note: skipped {summary['skipped_lines']} line(s) of results.jsonl that are no trial records")
    return "\n\n".join(blocks)


def _shifts_table(summary: dict[str, Any]) -> str:
    if "camera_shifts" not in summary:
        return _table(summary)
    blocks = [f"camera shift {name}:\n{_table(s)}" for name, s in summary["camera_shifts"].items()]
    blocks.append("\n".join(["by camera shift:", *(_line({**s["all"], "name": name}) for name, s in summary["camera_shifts"].items())]))
    if summary["seeds"]:
        blocks.append(_seeds_line(summary["seeds"]))
    return "\n\n".join(blocks)


def _seeds_line(seeds: dict[str, Any]) -> str:
    spread = seeds["spread"]
    each = ", ".join(f"seed {p['seed']} {p['successes']}/{p['trials']} {p['rate']:.1%}" for p in seeds["per_seed"])
    return f"{'over seeds (mean ± sd)':44s} {spread['mean']:.1%} ± {spread['sd']:.1%} of {spread['seeds']} seeds: {each}"


def _line(row: dict[str, Any], indent: str = "") -> str:
    lo, hi = row["ci95"]
    return (
        f"{indent + row['name']:44.44s} {row['successes']:>5d}/{row['trials']:<5d} {row['rate']:6.1%}  "
        f"[{lo:5.1%}, {hi:5.1%}]  {row['errors']}"
    )


def _table(summary: dict[str, Any]) -> str:
    lines = [f"{'':44s} {'succ/trials':>11s} {'rate':>6s}  {'95% Wilson':>13s}  errors"]
    for suite in summary["suites"]:
        for task in (t for t in summary["tasks"] if t["suite"] == suite["suite"]):
            lines.append(_line(task, "  "))
        lines.append(_line(suite))
    lines.append(_line(summary["all"]))
    lines.append(f"{'macro average over suites':44s} {'':11s} {summary['macro_rate']:6.1%}")
    if summary["seeds"]:
        lines.append(_seeds_line(summary["seeds"]))
    if not summary["protocol_step_limits"]:
        lines.append("note: step limits overridden (--max-steps): not the paper's protocol")
    return "\n".join(lines)


def plot(summary: dict[str, Any], path: Path) -> Path:
    """Bar chart of the task and suite rates with their Wilson intervals; at several camera shifts
    or withholdings, the pooled rate against the shift, one line per withholding. With several
    seeds, each seed's rate is a point beside its pooled rate."""
    plt = pyplot()
    if "camera_shifts" in summary or "withheld" in summary:
        return _plot_conditions(summary, path, plt)
    rows = [*summary["tasks"], *summary["suites"], summary["all"]]
    colours = ["tab:blue"] * len(summary["tasks"]) + ["tab:orange"] * len(summary["suites"]) + ["tab:green"]
    rates = [r["rate"] for r in rows]
    errors = interval_errors(rows)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.45 * len(rows) + 2), 4.5))
    ax.bar(range(len(rows)), rates, yerr=errors, color=colours, capsize=3)
    if summary["seeds"]:
        seed_points(ax, len(rows) - 1, [p["rate"] for p in summary["seeds"]["per_seed"]])
    ax.set_xticks(range(len(rows)), [f"{r['name']}\n{r['successes']}/{r['trials']}" for r in rows], rotation=60, ha="right", fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% Wilson interval)")
    ax.set_title(f"LIBERO success; macro average {summary['macro_rate']:.1%}")
    if summary["seeds"]:
        ax.legend(fontsize=8)
    return save(fig, path)


def _plot_conditions(summary: dict[str, Any], path: Path, plt: Any) -> Path:
    groups = summary["withheld"] if "withheld" in summary else {label(summary["withhold"]): summary}
    by_shift = {name: g.get("camera_shifts") or {g["camera_shift"]: g} for name, g in groups.items()}
    shifts = shift_order(s for g in by_shift.values() for s in g)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.0 * len(shifts) + 2), 4.0))
    legend = "one seed"  # one legend entry for all seed points
    for i, (name, at_shift) in enumerate(by_shift.items()):
        xs = [k + 0.1 * (i - (len(by_shift) - 1) / 2) for k, s in enumerate(shifts) if s in at_shift]
        rows = [at_shift[s] for s in shifts if s in at_shift]
        ax.errorbar(
            xs,
            [r["all"]["rate"] for r in rows],
            yerr=interval_errors([r["all"] for r in rows]),
            marker="o",
            capsize=4,
            color=f"C{i}",
            label=f"withheld: {name}" if "withheld" in summary else None,
        )
        for x, r in zip(xs, rows, strict=True):
            if r["seeds"]:
                seed_points(ax, x, [p["rate"] for p in r["seeds"]["per_seed"]], legend)
                legend = None
    ax.set_xticks(range(len(shifts)), shifts)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("camera shift")
    ax.set_ylabel("success rate (95% Wilson interval)")
    ax.set_title("LIBERO success by condition (all trials of each)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    return save(fig, path)

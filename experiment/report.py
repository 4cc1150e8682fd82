"""`g3vla-experiment report DIR` (and the end of every `run`): DIR/results.json, DIR/results.md and
the figures, from the experiment folder alone (experiment/results.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from experiment.figures import (
    ABLATION,
    CAMERA_SHIFT,
    LOSSES,
    SUCCESS_VS_STEP,
    ablation_figure,
    camera_shift_figure,
    loss_figure,
    success_vs_step_figure,
)
from experiment.results import summarize
from experiment.scheduler import seconds
from experiment.steps import write_json_atomic

RESULTS_JSON, RESULTS_MD = "results.json", "results.md"


def write_report(out: Path) -> dict[str, Any]:
    out = Path(out)
    summary = summarize(out)
    figures = {}
    if any(v["pooled"] for v in summary["variants"]):
        figures["ablation"] = ablation_figure(summary, out / ABLATION).name
    for name, made in (
        ("losses", loss_figure(summary["experiment"], _metrics(summary, out), out / LOSSES)),
        ("success_vs_step", success_vs_step_figure(summary, out / SUCCESS_VS_STEP)),
        ("camera_shift", camera_shift_figure(summary, out / CAMERA_SHIFT)),
    ):
        if made is not None:
            figures[name] = made.name
    summary["figures"] = figures
    write_json_atomic(out / RESULTS_JSON, summary)
    (out / RESULTS_MD).write_text(format_markdown(summary))
    return summary


def _metrics(summary: dict[str, Any], out: Path) -> dict[str, list[list[dict[str, Any]]]]:
    """Each variant's training runs' metrics, one list per seed."""
    from trainer.metrics import read_metrics

    return {v["name"]: [read_metrics(out / t["run"] / "metrics.jsonl") for t in v["training"]] for v in summary["variants"]}


def interval(ci: list[float]) -> str:
    return f"[{ci[0]:.1%}, {ci[1]:.1%}]"


def seeds_cell(spread: dict[str, Any]) -> str:
    if not spread["seeds"]:
        return "-"
    sd = f" ± {spread['sd']:.1%}" if spread["sd"] is not None else ""
    return f"{spread['mean']:.1%}{sd} ({spread['seeds']} seed{'s' if spread['seeds'] > 1 else ''})"


def difference_cell(diff: dict[str, Any] | None) -> str:
    return "-" if diff is None else f"{diff['difference']:+.1%} [{diff['ci95'][0]:+.1%}, {diff['ci95'][1]:+.1%}]"


def paired_cell(diff: dict[str, Any] | None) -> str:
    return "-" if diff is None else f"{difference_cell(diff)} ({diff['only_a']}:{diff['only_b']} of {diff['pairs']})"


def format_markdown(summary: dict[str, Any]) -> str:
    variants = summary["variants"]
    tasks = sorted({(t["suite"], t["task_id"]) for v in variants for t in v["tasks"]})
    lines = [f"# Experiment {summary['experiment']}", ""]
    if not summary["protocol_step_limits"]:
        lines += ["Step limits overridden (evaluation.max_steps): not the paper's protocol.", ""]
    baseline = summary["baseline"] or "baseline"
    head = [
        "variant",
        "success",
        "95% Wilson",
        "over seeds (mean ± sd)",
        f"vs {baseline} [95%]",
        f"paired vs {baseline} [95%]",
        *(f"{s} {t}" for s, t in tasks),
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for v in variants:
        by_task = {(t["suite"], t["task_id"]): t for t in v["tasks"]}
        if v["pooled"] is None:
            lines.append("| " + " | ".join([v["name"], "pending", *["-"] * (len(head) - 2)]) + " |")
            continue
        p = v["pooled"]
        other = "" if v["vs_baseline"] is None or v["baseline"] == summary["baseline"] else f" vs {v['baseline']}"
        cells = [
            v["name"] + ("" if v["complete"] else " (partial)"),
            f"{p['successes']}/{p['trials']} ({p['rate']:.1%})",
            interval(p["ci95"]),
            seeds_cell(v["over_seeds"]),
            difference_cell(v["vs_baseline"]) + other,
            paired_cell(v["vs_baseline_paired"]) + other,
        ]
        cells += [
            f"{by_task[t]['successes']}/{by_task[t]['trials']} {interval(by_task[t]['ci95'])}" if t in by_task else "-" for t in tasks
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Difference to the baseline (the baseline trained on the same data): {summary['difference_method']}.",
        f"Paired: {summary['paired_method']}; (k:m of n) counts the n matched trials that only the variant (k) or only the "
        "baseline (m) succeeded in.",
        "Over seeds: each seed's rate over its own trials, their mean and sample standard deviation.",
        "",
    ]
    lines += _blind_notes(summary) + _withheld_table(summary)
    if summary["camera_shifts"] != ["none"] and summary["camera_shifts"]:
        lines += _shift_table(summary)
    for name, title in (
        ("ablation", "Ablation"),
        ("losses", "Training action loss"),
        ("success_vs_step", "Success during training"),
        ("camera_shift", "Success against camera shift"),
    ):
        if name in summary.get("figures", {}):
            lines += [f"![{title}]({summary['figures'][name]})", ""]
    lines += ["## Training runs", "", "| variant | seed | steps | final loss | wall | loss curve |", "|---|---|---|---|---|---|"]
    for v in variants:
        for t in v["training"]:
            loss = "-" if t["final_loss"] is None else f"{t['final_loss']:.4f}"
            curve = f"[loss.png]({t['loss_curve']})" if t["loss_curve"] else "-"
            lines.append(
                f"| {v['name']} | {t['seed']} | {t['steps']} | {loss} "
                f"| {seconds(t['wall_s']) if t['wall_s'] is not None else '-'} | {curve} |"
            )
    checkpointed = [v for v in variants if len(v["checkpoints"]) > 1]
    if checkpointed:
        lines += ["", "## Success by training step", "", "| variant | step | success | 95% Wilson |", "|---|---|---|---|"]
        for v in checkpointed:
            lines += [
                f"| {v['name']} | {c['step']} | {c['successes']}/{c['trials']} ({c['rate']:.1%}) | {interval(c['ci95'])} |"
                for c in v["checkpoints"]
            ]
    lines += [
        "",
        "## Steps",
        "",
        "Wall time of the attempt that finished each step (an interrupted attempt's time is not counted).",
        "",
        "| step | folder | status | wall |",
        "|---|---|---|---|",
    ]
    for s in summary["steps"]:
        wall = seconds(s["wall_s"]) + (" (resumed)" if s["resumed"] else "") if s["wall_s"] is not None else "-"
        lines.append(f"| {s['kind']} {s['name']} | {s['folder']} | {s['status']} | {wall} |")
    return "\n".join(lines) + "\n"


def _blind_notes(summary: dict[str, Any]) -> list[str]:
    """What each blind control (images constant in training and evaluation) says about the benchmark."""
    lines = []
    for b in summary.get("blind_controls", []):
        p = b["pooled"]
        said = (
            f"Blind control: {b['variant']} (every image a constant) succeeds in {p['successes']}/{p['trials']} ({p['rate']:.1%}), "
            f"{difference_cell(b['vs_baseline'])} against {b['baseline']}"
        )
        if b["images_matter"]:
            lines += [f"{said}: the images matter on these trials.", ""]
        else:
            lines += [
                f"**{said}: the state and the prompt alone do as well as the baseline here, so these trials cannot show what the images "
                "are used for, and the differences between variants above say nothing about vision.**",
                "",
            ]
    return lines


def _withheld_table(summary: dict[str, Any]) -> list[str]:
    """Success with cameras withheld (a mid-grey image, true calibration) against the same policies
    on the same trials with nothing withheld."""
    rows = [(v, w) for v in summary["variants"] for w in v.get("withheld", [])]
    if not rows:
        return []
    lines = [
        "## Success with cameras withheld",
        "",
        "A withheld camera is sent as a mid-grey image with its true K and pose.",
        "",
        "| variant | withheld | success | 95% Wilson | over seeds (mean ± sd) | vs nothing withheld, paired [95%] |",
        "|---|---|---|---|---|---|",
    ]
    for v, w in rows:
        seeds = seeds_cell(w["seeds"]["spread"]) if w["seeds"] else "-"
        lines.append(
            f"| {v['name']} | {w['name']} | {w['successes']}/{w['trials']} ({w['rate']:.1%}) | {interval(w['ci95'])} | {seeds} | "
            f"{paired_cell(w['vs_nothing_withheld_paired'])} |"
        )
    return [*lines, ""]


def _shift_table(summary: dict[str, Any]) -> list[str]:
    """Success per variant at each camera shift, then its difference to the variant's baseline there."""
    shifts = summary["camera_shifts"]
    head = " | ".join(shifts)
    lines = ["## Success by camera shift", "", f"| variant | {head} |", "|---|" + "---|" * len(shifts)]
    for v in summary["variants"]:
        rows = [v["by_shift"].get(name) for name in shifts]
        cells = ["-" if r is None else f"{r['successes']}/{r['trials']} {interval(r['ci95'])}" for r in rows]
        lines.append(f"| {v['name']} | " + " | ".join(cells) + " |")
    compared = [v for v in summary["variants"] if v["vs_baseline_by_shift"]]
    if compared:
        lines += [
            "",
            "Difference to the baseline trained on the same data, paired (k:m of n as above) and unpaired (Newcombe):",
            "",
            f"| variant | interval | {head} |",
            "|---|---|" + "---|" * len(shifts),
        ]
        for v in compared:
            pair = f"{v['name']} - {v['baseline']}"
            lines.append(
                f"| {pair} | paired | " + " | ".join(paired_cell(v["vs_baseline_paired_by_shift"].get(name)) for name in shifts) + " |"
            )
            lines.append(
                f"| {pair} | Newcombe | " + " | ".join(difference_cell(v["vs_baseline_by_shift"].get(name)) for name in shifts) + " |"
            )
    return [*lines, ""]

"""The experiment's figures (matplotlib, Agg): the ablation in the shape of the paper's figure (one
bar per variant with its 95% Wilson interval and one point per training seed, dashed lines at the
baseline's and the full model's rates), the training action loss of every run, success against training step when checkpoints were
evaluated, success against camera shift when policies were evaluated under several, and where the
picked object started in the trials each policy won and lost."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from evaluation.plotting import interval_errors, pyplot, save, seed_points

ABLATION, LOSSES, SUCCESS_VS_STEP, CAMERA_SHIFT = "ablation.png", "loss_curves.png", "success_vs_step.png", "camera_shift.png"


def ablation_figure(summary: dict[str, Any], path: Path) -> Path:
    plt = pyplot()
    shown = [v for v in summary["variants"] if v["pooled"]]
    rates = [v["pooled"]["rate"] for v in shown]
    errors = interval_errors([v["pooled"] for v in shown])
    fig, ax = plt.subplots(figsize=(max(5.0, 1.1 * len(shown) + 2), 4.2))
    colours = ["tab:gray" if v["name"] == summary["baseline"] else "tab:blue" for v in shown]
    ax.bar(range(len(shown)), rates, yerr=errors, capsize=4, color=colours)
    for k, v in enumerate(shown):
        seed_points(ax, k, [s["rate"] for s in v["per_seed"]], "one seed" if k == 0 else None)
    for name, style in ((summary["baseline"], "tab:gray"), ("full", "tab:red")):
        row = next((v for v in shown if v["name"] == name), None)
        if row is not None:
            ax.axhline(row["pooled"]["rate"], linestyle="--", linewidth=1, color=style, label=f"{name} {row['pooled']['rate']:.1%}")
    ax.set_xticks(range(len(shown)), [f"{v['name']}\n{v['pooled']['successes']}/{v['pooled']['trials']}" for v in shown], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% Wilson interval)")
    ax.set_title(f"{summary['experiment']}: ablation")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=8)
    return save(fig, path)


def loss_figure(title: str, runs: dict[str, list[list[dict[str, Any]]]], path: Path) -> Path | None:
    """Action loss against step of every run (each variant's runs, one per seed, as trainer/metrics.py
    records them), one colour per variant; None when no run logged any. The action loss, not the
    total: the total adds the distillation term only some variants have."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    drawn = False
    for i, (variant, records_per_run) in enumerate(runs.items()):
        for k, records in enumerate(r for r in records_per_run if r):
            ax.plot(
                [r["step"] for r in records], [r["loss_act"] for r in records], color=f"C{i}", linewidth=1, label=None if k else variant
            )
            drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("action loss (flow matching), one line per seed")
    ax.set_title(f"{title}: training action loss")
    ax.legend(fontsize=8)
    return save(fig, path)


def success_vs_step_figure(summary: dict[str, Any], path: Path) -> Path | None:
    """Success (pooled over seeds) at each evaluated checkpoint; None without intermediate checkpoints."""
    curves = [v for v in summary["variants"] if len(v["checkpoints"]) > 1]
    if not curves:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, v in enumerate(curves):
        steps = [c["step"] for c in v["checkpoints"]]
        ax.errorbar(
            steps,
            [c["rate"] for c in v["checkpoints"]],
            capsize=3,
            marker="o",
            color=f"C{i}",
            label=v["name"],
            yerr=interval_errors(v["checkpoints"]),
        )
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("training step")
    ax.set_ylabel("success rate (95% Wilson interval)")
    ax.set_title(f"{summary['experiment']}: success during training")
    ax.legend(fontsize=8)
    return save(fig, path)


def camera_shift_figure(summary: dict[str, Any], path: Path) -> Path | None:
    """Success (pooled over seeds and tasks) at each camera shift, one line per variant, and beside
    it each variant's difference to its baseline at each shift (the paired interval where trials
    pair up, Newcombe's otherwise); None when evaluations ran at one shift."""
    shifts = summary["camera_shifts"]
    if len(shifts) < 2:
        return None
    plt = pyplot()
    compared = [v for v in summary["variants"] if any(d is not None for d in v["vs_baseline_by_shift"].values())]
    panels = 2 if compared else 1
    fig, axes = plt.subplots(1, panels, figsize=(panels * max(6.0, 1.2 * len(shifts) + 2), 4.2), squeeze=False)
    success, colours = axes[0][0], {v["name"]: f"C{i}" for i, v in enumerate(summary["variants"])}

    def offsets(i: int, count: int, at: list[int]) -> list[float]:  # side by side, so intervals do not overlap
        return [k + (i - (count - 1) / 2) * 0.6 / max(1, count) for k in at]

    for i, v in enumerate(summary["variants"]):
        at = [k for k, name in enumerate(shifts) if name in v["by_shift"]]
        rows = [v["by_shift"][shifts[k]] for k in at]
        if rows:
            success.errorbar(
                offsets(i, len(summary["variants"]), at),
                [r["rate"] for r in rows],
                capsize=3,
                marker="o",
                color=colours[v["name"]],
                label=v["name"],
                yerr=interval_errors(rows),
            )
    success.set_ylim(0, 1.05)
    success.set_ylabel("success rate (95% Wilson interval)")
    success.set_title(f"{summary['experiment']}: success against camera shift")
    for i, v in enumerate(compared):
        diffs = {name: v["vs_baseline_paired_by_shift"].get(name) or v["vs_baseline_by_shift"].get(name) for name in shifts}
        at = [k for k, name in enumerate(shifts) if diffs[name] is not None]
        rows = [diffs[shifts[k]] for k in at]
        axes[0][1].errorbar(
            offsets(i, len(compared), at),
            [d["difference"] for d in rows],
            capsize=3,
            marker="o",
            color=colours[v["name"]],
            label=f"{v['name']} - {v['baseline']}",
            yerr=interval_errors(rows, "difference"),
        )
    if compared:
        axes[0][1].axhline(0.0, color="black", linewidth=0.8)
        axes[0][1].set_ylabel("difference in success (95%, paired where trials pair)")
        axes[0][1].set_title("difference to the baseline trained on the same data")
    for ax in axes[0]:
        ax.set_xticks(range(len(shifts)), shifts)
        ax.set_xlabel("camera shift at evaluation")
        ax.legend(fontsize=8)
    return save(fig, path)


def starts_figure(title: str, panels: dict[str, dict[str, list[Any]]], path: Path) -> Path:
    """Where the picked object started (world x, y in cm) in each placement, a row per variant and a
    column per task (`panels`: variant -> task label -> experiment/starts.py Starts): green where
    every trial from it succeeded (one per training seed and camera shift), orange where some did,
    a grey cross where none did."""
    plt = pyplot()
    variants, tasks = list(panels), list(dict.fromkeys(t for by_task in panels.values() for t in by_task))
    fig, axes = plt.subplots(
        len(variants), len(tasks), figsize=(3.2 * len(tasks), 3.0 * len(variants)), squeeze=False, sharex="col", sharey="col"
    )
    for row, variant in enumerate(variants):
        for col, task in enumerate(tasks):
            ax, points = axes[row][col], panels[variant].get(task, [])
            for kind, pick, style in OUTCOMES:
                chosen = [p for p in points if pick(p)]
                ax.scatter([100 * p.x for p in chosen], [100 * p.y for p in chosen], label=kind, **style)
            won = sum(p.successes for p in points), sum(p.trials for p in points)
            ax.set_title(f"{variant}, {task}: {won[0]}/{won[1]}", fontsize=8)
            ax.set_aspect("equal", adjustable="box")
            ax.tick_params(labelsize=7)
            if col == 0:
                ax.set_ylabel("y (cm)", fontsize=8)
            if row == len(variants) - 1:
                ax.set_xlabel("x (cm)", fontsize=8)
    fig.suptitle(f"{title}: where the picked object started, by outcome", fontsize=10)
    axes[0][0].legend(fontsize=6, loc="best")
    return save(fig, path)


# A placement's outcome over its trials (training seeds, camera shifts): its legend label, test, marker.
OUTCOMES = (
    ("no trial won", lambda p: p.successes == 0, {"marker": "x", "color": "tab:gray", "s": 14}),
    ("some trials won", lambda p: 0 < p.successes < p.trials, {"marker": "o", "color": "tab:orange", "s": 16}),
    ("every trial won", lambda p: p.successes == p.trials, {"marker": "o", "color": "tab:green", "s": 16}),
)

"""The run's metrics: OUT/metrics.jsonl (one JSON object per logged step) and OUT/loss.png.

Each record has at least step (optimiser steps done, counted across stages), stage (1-based),
loss, loss_act, loss_distill and lr. A resumed run first drops the records after its checkpoint,
so the file reads as one uninterrupted run.
"""

from __future__ import annotations

import itertools
import json
import statistics
from pathlib import Path


class MetricsLog:
    def __init__(self, path: Path, keep_until: int | None = None):
        """`keep_until`: keep the records with step <= keep_until (resume); None starts afresh."""
        self.path = Path(path)
        records = read_metrics(self.path) if keep_until is not None else []
        self.records = [r for r in records if r["step"] <= (keep_until or 0)]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text("".join(json.dumps(r) + "\n" for r in self.records))

    def log(self, record: dict) -> None:
        self.records.append(record)
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")


def read_metrics(path: Path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def plot_losses(records: list[dict], path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    steps = [r["step"] for r in records]
    for ax, key in zip(axes, ("loss", "loss_act", "loss_distill"), strict=True):
        ax.plot(steps, [r[key] for r in records], lw=1.2)
        ax.set_title(key)
        ax.set_xlabel("step")
        if records and all(r[key] > 0 for r in records):
            ax.set_yscale("log")
        for a, b in itertools.pairwise(records):
            if b["stage"] != a["stage"]:
                ax.axvline(a["step"], color="grey", ls="--", lw=0.8)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_summary(records: list[dict], tail: float = 0.1) -> dict:
    """What a table says of a run: its steps, the median step time of the logged steps (each record's
    `step_time_s` is the time of that one step), their product (the training's time without start-up,
    checkpoints and pauses, which a resumed run's wall time would mix in), and the mean action loss
    over the last `tail` of the steps (one logged step's loss is noisy)."""
    steps = records[-1]["step"]
    times = [r["step_time_s"] for r in records if "step_time_s" in r]
    median = statistics.median(times) if times else None
    last = [r["loss_act"] for r in records if r["step"] > steps * (1 - tail)]
    return {
        "steps": steps,
        "median_step_s": median,
        "steps_times_median_s": None if median is None else steps * median,
        "final_action_loss": statistics.fmean(last),
    }

"""The learning-rate schedule's exact values (warmup from peak / (warmup + 1) up to the peak, then
cosine decay to the end value over the rest of the stage), by hand, and the trainer using them step
by step."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner
from support.trainer import tiny_recipe, write_recipe

from trainer.cli import main
from trainer.schedule import learning_rate

# warmup 4 of 10 steps, peak 1.0, end 0.1. Warmup: 1/5 + (4/5) * k / 4 = 0.2 (k + 1).
# Decay over the 6 steps after warmup: 0.1 + 0.9 * (1 + cos(pi * (k - 4) / 6)) / 2.
HAND = {
    0: 0.2,
    1: 0.4,
    3: 0.8,  # the last warmup step
    4: 1.0,  # the end of warmup: the peak, exactly
    5: 0.1 + 0.45 * (1 + 0.8660254037844387),  # cos(pi / 6)
    7: 0.55,  # half way through the decay
    9: 0.1 + 0.45 * (1 - 0.8660254037844387),  # the last step: cos(5 pi / 6)
}


@pytest.mark.parametrize(("step", "expected"), sorted(HAND.items()))
def test_schedule_values_by_hand(step, expected):
    assert learning_rate(step, warmup=4, total=10, peak=1.0, end=0.1) == pytest.approx(expected, rel=1e-12)


def test_no_warmup_starts_at_the_peak_and_decay_stays_at_the_end_value():
    assert learning_rate(0, warmup=0, total=5, peak=2e-3, end=1e-4) == pytest.approx(2e-3, rel=1e-12)
    assert learning_rate(4, warmup=0, total=5, peak=2e-3, end=1e-4) == pytest.approx(
        1e-4 + 0.95e-3 * (1 - 0.8090169943749475), rel=1e-12
    )  # cos(4 pi / 5)
    assert learning_rate(12, warmup=0, total=5, peak=2e-3, end=1e-4) == pytest.approx(1e-4, rel=1e-12)  # past the stage: the end value


@pytest.mark.slow
def test_training_uses_the_schedule_of_each_stage_from_its_first_step(trainer_cache, tmp_path):
    """metrics.jsonl's lr per step: warmup 2 of 4 steps in stage 1, then stage 2 starts its own."""
    recipe = tiny_recipe(stage1_steps=4, stage2_steps=2, peak_lr=3e-3, end_lr=3e-4, log_every=1, checkpoint_every=100)
    recipe["stages"][0]["warmup"] = 2
    recipe["stages"][1]["warmup"] = 1
    args = [
        "--cache",
        str(trainer_cache),
        "--recipe",
        str(write_recipe(tmp_path / "recipe.json", recipe)),
        "--out",
        str(tmp_path / "run"),
        "--threads",
        "1",
        "--quiet",
    ]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    lrs = [json.loads(line)["lr"] for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    peak, end = 3e-3, 3e-4
    expected = [
        peak / 3,
        2 * peak / 3,
        peak,
        end + (peak - end) / 2,  # stage 1: warmup 2, decay over 2 steps
        peak / 2,
        peak,  # stage 2: warmup 1 of 2 steps, then the peak
    ]
    assert lrs == pytest.approx(expected, rel=1e-12)

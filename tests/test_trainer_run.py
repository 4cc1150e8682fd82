"""Training runs: a short run lowers the distillation loss clearly; --resume equals an uninterrupted
run; the CLI writes metrics.jsonl, loss.png, checkpoints and inference weights; the ablation
switches change what they say."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from safetensors import safe_open
from safetensors.torch import load_file
from support.trainer import run, tiny_recipe, write_recipe

from trainer.cli import main
from trainer.data_spec import DataSpec
from trainer.policies import build_policy
from trainer.recipe import recipe_from_dict, with_overrides


def _cache(request, which: str):
    if which == "synthetic":
        return request.getfixturevalue("trainer_cache")
    try:
        return request.getfixturevalue("libero_cache")  # a session fixture of tests/conftest.py, when present
    except pytest.FixtureLookupError:
        pytest.skip("no libero_cache fixture (a cache built from recorded LIBERO data)")


@pytest.mark.slow
@pytest.mark.parametrize("which", ["synthetic", "libero"])
def test_short_run_lowers_the_distillation_loss_clearly(request, which, tmp_path):
    cache = _cache(request, which)
    result = run(cache, tmp_path / "run", tiny_recipe(stage1_steps=30, stage2_steps=0, peak_lr=1e-2, end_lr=1e-3, checkpoint_every=1000))
    distill = [r["loss_distill"] for r in result.records]
    assert len(distill) == 30 and all(np.isfinite(distill))
    first, last = np.mean(distill[:3]), np.mean(distill[-5:])
    assert last < 0.7 * first, f"distillation loss {first:.4f} -> {last:.4f}: {np.round(distill, 3).tolist()}"


@pytest.mark.slow
def test_resume_equals_an_uninterrupted_run(trainer_cache, tmp_path):
    recipe = tiny_recipe(stage1_steps=3, stage2_steps=3, checkpoint_every=2)
    whole = run(trainer_cache, tmp_path / "whole", recipe)
    # Interrupted after step 5: the last checkpoint is step 4 (stage 2), so step 5 is done twice.
    part = run(trainer_cache, tmp_path / "split", recipe, stop_after=5)
    assert not part.finished and part.steps == 5
    resumed = run(trainer_cache, tmp_path / "split", {**recipe, "workers": 1}, resume=True)  # workers do not change results
    assert resumed.finished and resumed.steps == 6
    keys = ("step", "stage", "loss", "loss_act", "loss_distill", "lr")
    assert [{k: r[k] for k in keys} for r in resumed.records] == [{k: r[k] for k in keys} for r in whole.records]
    a = load_file(tmp_path / "whole" / "checkpoints" / "step_0000006" / "model.safetensors")
    b = load_file(tmp_path / "split" / "checkpoints" / "step_0000006" / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)
    # And from the stage boundary: resuming at the end of stage 1 starts stage 2 from its checkpoint.
    run(trainer_cache, tmp_path / "boundary", recipe, stop_after=3)
    from_boundary = run(trainer_cache, tmp_path / "boundary", recipe, resume=True)
    assert [r["loss"] for r in from_boundary.records] == [r["loss"] for r in whole.records]


@pytest.mark.slow
def test_cli_writes_metrics_plot_checkpoints_and_inference_weights(trainer_cache, tmp_path):
    recipe = write_recipe(tmp_path / "recipe.json", tiny_recipe(stage1_steps=2, stage2_steps=2, checkpoint_every=100))
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["--cache", str(trainer_cache), "--recipe", str(recipe), "--out", str(out), "--threads", "1"])
    assert result.exit_code == 0, result.output
    assert result.stdout.strip().splitlines()[-1] == str(out)

    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3, 4] and [r["stage"] for r in records] == [1, 1, 2, 2]
    for r in records:
        assert {"step", "stage", "loss", "loss_act", "loss_distill", "lr"} <= set(r)
        lam_act, lam_distill = (0.1, 1.0) if r["stage"] == 1 else (1.0, 0.05)
        assert r["loss"] == pytest.approx(lam_act * r["loss_act"] + lam_distill * r["loss_distill"], rel=1e-5)
    assert (out / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    for step in ("step_0000002", "step_0000004"):  # the end of each stage
        ckpt = out / "checkpoints" / step
        assert load_file(ckpt / "model.safetensors")
        moments = load_file(ckpt / "optimizer.safetensors")
        assert any(k.endswith("/exp_avg_sq") for k in moments) and any(k.endswith("/step") for k in moments)
        state = json.loads((ckpt / "state.json").read_text())
        assert state["stage_complete"] and state["recipe"]["name"] == "tiny_test"
    stage1 = load_file(out / "checkpoints" / "step_0000002" / "optimizer.safetensors")
    assert all(k.startswith(("geometry.", "point_head.")) for k in stage1)  # stage 1 optimises geometry only

    with safe_open(str(out / "policy.safetensors"), "pt") as f:
        names = list(f.keys())
        meta = json.loads(f.metadata()["g3vla"])
    assert names and not any(n.startswith("point_head.") for n in names)  # training-only head left out
    assert meta["data_spec"]["cameras"] == ["front", "side"] and "observation.state" in meta["normalisation"]


@pytest.mark.slow
def test_a_second_run_into_the_same_folder_needs_resume(trainer_cache, tmp_path):
    recipe = write_recipe(tmp_path / "recipe.json", tiny_recipe(stage1_steps=1, stage2_steps=0))
    args = ["--cache", str(trainer_cache), "--recipe", str(recipe), "--out", str(tmp_path / "run"), "--threads", "1", "--quiet"]
    assert CliRunner().invoke(main, args).exit_code == 0
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 1 and "pass --resume" in again.stderr


SPEC = DataSpec(cameras=("front", "side"), state_dim=8, action_dim=7, chunk_size=4, image_size=224, fps=10)


def test_ablation_switches():
    base = recipe_from_dict(tiny_recipe())
    no_ray = build_policy(with_overrides(base, no_ray=True), SPEC)
    assert no_ray.geometry.ray_embedding is None and not any("ray_embedding" in n for n, _ in no_ray.named_parameters())
    assert build_policy(base, SPEC).geometry.ray_embedding is not None
    assert with_overrides(base, no_prope=True).geometry.prope is False
    one = with_overrides(base, one_stage=True)
    assert [s.train for s in one.stages] == ["all"] and one.stages[0].lambda_distill == 0.05
    assert one.stages[0].steps == sum(s.steps for s in base.stages)  # the same budget as the curriculum
    steps = with_overrides(base, stage1_steps=7, stage2_steps=9)
    assert [s.steps for s in steps.stages] == [7, 9]

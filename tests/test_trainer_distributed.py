"""Training on several ranks (gloo on the CPU) computes what one rank computes on the whole batch:
2 ranks x 4 (under torchrun, and under --nproc) against 1 rank x 8, and 1 rank x 2 accumulation
steps of 4, across the stage change; a 2-rank run interrupted and resumed on 1 rank; a batch that
does not divide is one line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file
from support.trainer import run, synthetic_cache, tiny_recipe, write_recipe

from trainer.cli import main
from trainer.distributed import Ranks
from trainer.metrics import read_metrics

slow = pytest.mark.slow  # starts processes, or trains: `make test-fast` leaves it out

# Stage 1 (geometry, with the distillation loss), then stage 2 (everything) from step 4; a global
# batch of 8 over the synthetic dataset's 12 frames, so steps cross an epoch; image shifts on, so
# the augmentation's draws are sliced too. Adam's eps is raised from 1e-8: some gradients are zero
# but for rounding (an attention key's bias: softmax ignores a shift shared by all keys), and with
# a tiny eps Adam scales that rounding noise, which differs with the batch split, up to whole
# learning-rate steps; at 1e-3 a gradient that small moves its weight by nothing visible.
RECIPE = tiny_recipe(batch_size=8, stage1_steps=3, stage2_steps=3, checkpoint_every=2, augment_shift=16, eps=1e-3)
LOSSES = ("loss", "loss_act", "loss_distill")


@pytest.fixture(scope="module")
def cache(tmp_path_factory, synthetic_dataset) -> Path:
    return synthetic_cache(tmp_path_factory, synthetic_dataset)


@pytest.fixture(scope="module")
def one_rank(cache, tmp_path_factory):
    """The reference: 1 rank, the whole batch of 8 per step."""
    out = tmp_path_factory.mktemp("one_rank") / "run"
    return run(cache, out, RECIPE), out


def _assert_same_run(records: list[dict], reference: list[dict], out: Path, reference_out: Path) -> None:
    assert [r["step"] for r in records] == [r["step"] for r in reference] == [1, 2, 3, 4, 5, 6]
    for got, want in zip(records, reference, strict=True):
        for key in LOSSES:
            assert got[key] == pytest.approx(want[key], rel=1e-5, abs=1e-7), (got["step"], key, got[key], want[key])
        # The gradient norm sums the point head's bias gradients over every pixel of the batch, in
        # another order on a half batch: float rounding alone moves it by about 1e-5 relative.
        assert got["grad_norm"] == pytest.approx(want["grad_norm"], rel=1e-4), (got["step"], got["grad_norm"], want["grad_norm"])
    a, b = load_file(out / "policy.safetensors"), load_file(reference_out / "policy.safetensors")
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=1e-5, atol=1e-6, msg=lambda m, n=name: f"{n}: {m}")


def _cli_args(cache: Path, recipe: Path, out: Path, *extra: str) -> list[str]:
    return ["--cache", str(cache), "--recipe", str(recipe), "--out", str(out), "--threads", "1", "--quiet", *extra]


@slow
def test_two_ranks_under_torchrun_equal_one_rank(cache, one_rank, tmp_path):
    reference, reference_out = one_rank
    recipe, out = write_recipe(tmp_path / "recipe.json", RECIPE), tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # Each rank with a DataLoader worker of its own: workers do not change what a rank reads.
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        "-m",
        "trainer.cli",
        *_cli_args(cache, recipe, out, "--workers", "1"),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().splitlines() == [str(out)]  # rank 0 alone reports
    _assert_same_run(read_metrics(out / "metrics.jsonl"), reference.records, out, reference_out)
    # Rank 0 alone writes: one record a step, checkpoints as one rank writes them.
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == sorted(p.name for p in (reference_out / "checkpoints").iterdir())


@slow
def test_gradient_accumulation_equals_the_whole_batch(cache, one_rank, tmp_path):
    reference, reference_out = one_rank
    out = tmp_path / "run"
    result = run(cache, out, {**RECIPE, "grad_accum": 2})
    _assert_same_run(result.records, reference.records, out, reference_out)


@slow
def test_two_fsdp_ranks_interrupted_resume_on_one_rank(cache, one_rank, tmp_path):
    """The hardest resume: the optimiser state in shards of another world size, mid stage 2 (a
    DDP run's checkpoint is whole files, as one rank's, which tests/test_trainer_run.py resumes)."""
    reference, reference_out = one_rank
    recipe, out = write_recipe(tmp_path / "recipe.json", RECIPE), tmp_path / "run"
    # 2 ranks (started by --nproc), stopped after step 5: the last checkpoint is step 4, in stage 2.
    from trainer.launch import run_local_ranks
    from trainer.recipe import recipe_from_dict
    from trainer.train import TrainRunConfig

    run = TrainRunConfig(cache=cache, out=out, recipe=recipe_from_dict(RECIPE), progress=False, threads=1, stop_after=5, fsdp=True)
    part = run_local_ranks(run, nproc=2)
    assert not part.finished and part.steps == 5
    assert max(p.name for p in (out / "checkpoints").iterdir()) == "step_0000004"
    # Mid stage 2: weights and optimiser state as shards, resharded on load.
    assert (out / "checkpoints" / "step_0000004" / "sharded").is_dir()
    resumed = CliRunner().invoke(main, _cli_args(cache, recipe, out, "--resume"))
    assert resumed.exit_code == 0, resumed.output
    _assert_same_run(read_metrics(out / "metrics.jsonl"), reference.records, out, reference_out)


@slow
def test_fsdp_on_two_ranks_equals_one_rank(cache, one_rank, tmp_path):
    reference, reference_out = one_rank
    recipe, out = write_recipe(tmp_path / "recipe.json", RECIPE), tmp_path / "run"
    result = CliRunner().invoke(main, _cli_args(cache, recipe, out, "--nproc", "2", "--fsdp"))
    assert result.exit_code == 0, result.output
    _assert_same_run(read_metrics(out / "metrics.jsonl"), reference.records, out, reference_out)  # policy.safetensors gathered whole
    assert all((p / "sharded" / ".metadata").is_file() and not (p / "model.safetensors").exists() for p in (out / "checkpoints").iterdir())


@slow
def test_ray_train_with_two_cpu_workers_equals_one_rank(cache, one_rank, tmp_path, monkeypatch):
    # Ray Train's controller polls its workers every 2 s by default: the run's last poll is idle time.
    monkeypatch.setenv("RAY_TRAIN_HEALTH_CHECK_INTERVAL_S", "0.1")
    reference, reference_out = one_rank
    recipe, out = write_recipe(tmp_path / "recipe.json", RECIPE), tmp_path / "run"
    result = CliRunner().invoke(main, _cli_args(cache, recipe, out, "--executor", "ray", "--nproc", "2"))
    assert result.exit_code == 0, result.output
    assert result.stdout.strip().splitlines()[-1] == str(out.resolve())
    _assert_same_run(read_metrics(out / "metrics.jsonl"), reference.records, out, reference_out)


@slow
def test_a_batch_that_does_not_divide_is_one_line(cache, tmp_path):
    recipe = write_recipe(tmp_path / "recipe.json", RECIPE)
    for extra in (["--nproc", "3"], ["--grad-accum", "3"]):
        result = CliRunner().invoke(main, _cli_args(cache, recipe, tmp_path / "run", *extra))
        assert result.exit_code == 1
        assert result.stderr.strip().splitlines() == [result.stderr.strip()] and "batch size 8 does not divide" in result.stderr
        assert not (tmp_path / "run").exists()


def test_rank_shares_tile_the_global_batch():
    """Each position of the global batch belongs to exactly one (rank, micro-step)."""
    positions = []
    for rank in range(2):
        ranks = Ranks(rank=rank, world=2)
        for micro in range(2):
            first = ranks.first_position(8, 2, micro)
            positions += range(first, first + ranks.share(8, 2))
    assert positions == list(range(8))


def test_a_ray_worker_that_does_not_see_the_cache_names_its_node(tmp_path):
    """What each Ray Train worker checks first (ray_train.check_shared_paths), run here as a worker runs it."""
    import socket

    from cache_schemas.errors import G3VLAError
    from trainer.ray_train import check_shared_paths
    from trainer.recipe import recipe_from_dict
    from trainer.train import TrainRunConfig

    run = TrainRunConfig(cache=tmp_path / "elsewhere" / "cache", out=tmp_path / "run", recipe=recipe_from_dict(RECIPE))
    with pytest.raises(G3VLAError, match=f"node {socket.gethostname()} does not see the cache at {tmp_path}/elsewhere/cache"):
        check_shared_paths(run)


def test_a_gpu_count_that_is_not_finite_is_one_line(tmp_path):
    result = CliRunner().invoke(main, ["--cache", str(tmp_path / "cache"), "--executor", "ray", "--gpus-per-worker", "nan"])
    assert result.exit_code == 1 and result.stderr.strip() == "error: Invalid value for '--gpus-per-worker': nan is not a finite number"


@slow
def test_more_gpus_than_the_ray_cluster_has_is_one_line(cache, tmp_path):
    """Before any worker starts: Ray would otherwise wait for the GPUs without end."""
    recipe = write_recipe(tmp_path / "recipe.json", RECIPE)
    result = CliRunner().invoke(
        main, _cli_args(cache, recipe, tmp_path / "run", "--executor", "ray", "--nproc", "2", "--gpus-per-worker", "1000")
    )
    assert result.exit_code == 1
    assert (
        result.stderr.strip()
        .splitlines()[-1]
        .startswith("error: 2 worker(s) x --gpus-per-worker 1000.0 need 2000 GPUs; the Ray cluster has ")
    )

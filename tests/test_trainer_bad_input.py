"""Bad input to `g3vla-train`: each case is one `error: ...` line on stderr and exit status 1."""

from __future__ import annotations

import json
import shutil

import pytest
from click.testing import CliRunner
from support.cli import assert_one_line_error
from support.trainer import copy_cache, set_cache_attrs, tiny_recipe, write_recipe

from trainer.cli import main


def _train(tmp_path, cache, *extra, recipe: dict | None = None) -> tuple[int, str]:
    recipe_file = write_recipe(tmp_path / "recipe.json", recipe or tiny_recipe(stage1_steps=1, stage2_steps=0))
    args = ["--cache", str(cache), "--recipe", str(recipe_file), "--out", str(tmp_path / "run"), "--threads", "1", "--quiet", *extra]
    result = CliRunner().invoke(main, args)
    return result.exit_code, result.stderr


def test_no_cache_at_the_path(tmp_path):
    assert_one_line_error(*_train(tmp_path, tmp_path / "nothing"), "no cache at")


def test_incomplete_cache(trainer_cache, tmp_path):
    import zarr

    cache = copy_cache(trainer_cache, tmp_path / "cache")
    zarr.open_array(zarr.storage.LocalStore(cache / "shard_done"), mode="r+")[1] = 0
    for name in ("episode_index", "frame_index"):  # shard 1 (rows 4-7) as if never written
        zarr.open_array(zarr.storage.LocalStore(cache / name), mode="r+")[4:8] = 0
    assert_one_line_error(*_train(tmp_path, cache), "incomplete", "1 of 3 shards")
    # Asked to, it trains on the finished shards.
    code, stderr = _train(tmp_path, cache, "--allow-incomplete")
    assert code == 0, stderr


def test_dataset_missing(trainer_cache, tmp_path):
    cache = copy_cache(trainer_cache, tmp_path / "cache")
    set_cache_attrs(cache, root=str(tmp_path / "gone"))
    assert_one_line_error(*_train(tmp_path, cache), "dataset of cache", "is missing", "--dataset")
    assert not (tmp_path / "gone").exists()  # nothing created in its place (LeRobot would mkdir it)


def test_dataset_changed(trainer_cache, tmp_path):
    cache = copy_cache(trainer_cache, tmp_path / "cache")
    original = json.loads((tmp_path / "cache" / "zarr.json").read_text())["attributes"]["g3vla_cache"]["dataset"]["root"]
    moved = tmp_path / "dataset"
    shutil.copytree(original, moved)
    info = json.loads((moved / "meta" / "info.json").read_text())
    info["fps"] = info["fps"] + 1  # a changed dataset
    (moved / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    set_cache_attrs(cache, root=str(moved))
    assert_one_line_error(*_train(tmp_path, cache), "built from another dataset", "rebuild the cache")


@pytest.mark.parametrize(
    ("key", "other"), [("rgb_key", "observation.images.side"), ("extrinsics_key", "observation.calib.side.extrinsics")]
)
def test_cache_whose_camera_reads_another_feature(trainer_cache, tmp_path, key, other):
    """The same dataset, unchanged, but the cache's profile says camera 'front' is another feature:
    not the data the cache was built from."""
    cache = copy_cache(trainer_cache, tmp_path / "cache")
    profile = json.loads((cache / "zarr.json").read_text())["attributes"]["g3vla_cache"]["dataset"]["profile"]
    assert profile["cameras"][0]["name"] == "front" and profile["cameras"][0][key] != other
    profile["cameras"][0][key] = other
    set_cache_attrs(cache, profile=profile)
    assert_one_line_error(*_train(tmp_path, cache), "built from another dataset", "rebuild the cache")


def test_dataset_that_moved_is_found_with_dataset_option(trainer_cache, tmp_path):
    cache = copy_cache(trainer_cache, tmp_path / "cache")
    original = json.loads((cache / "zarr.json").read_text())["attributes"]["g3vla_cache"]["dataset"]["root"]
    moved = shutil.copytree(original, tmp_path / "moved")
    set_cache_attrs(cache, root=str(tmp_path / "gone"))
    code, stderr = _train(tmp_path, cache, "--dataset", str(moved))
    assert code == 0, stderr


def test_fewer_views_than_the_policy_expects(trainer_cache, tmp_path):
    assert_one_line_error(
        *_train(tmp_path, trainer_cache, recipe=tiny_recipe(num_views=3, stage1_steps=1)), "2 camera view(s)", "fewer than", "(3)"
    )


@pytest.mark.parametrize(
    ("change", "needles"),
    [
        ({"stagez": []}, ["unknown key 'stagez'", "known: name, policy, stages"]),
        ({"policy": "big"}, ["recipe.json: policy: ", "'small' or 'pi0'", '"big"']),
        ({"batch_size": 0}, ["batch_size", "greater than or equal to 1"]),
        ({"batch_size": "4"}, ["batch_size", "valid integer", '"4"']),
        ({"batch_size": 2.5}, ["batch_size", "valid integer", "2.5"]),
        ({"seed": -1}, ["seed", "greater than or equal to 0"]),
        ({"chunk_size": 0}, ["chunk_size", "greater than or equal to 1"]),
        ({"precision": "fp16"}, ["precision", "'bf16' or 'fp32'"]),
        ({"stage1_steps": 0, "stage2_steps": 0}, ["0 steps in all"]),
        ({"small": {"stem": "resnet"}}, ["small.stem", "'patch' or 'conv'"]),
        ({"geometry": {"heads": 0}}, ["geometry.heads"]),
        ({"augment_shift": 10**9}, ["augment_shift", "less than 224"]),
        ({"peak_lr": float("nan")}, ["recipe.json: peak_lr: input should be a finite number (got nan)"]),
    ],
)
def test_malformed_recipe(trainer_cache, tmp_path, change, needles):
    """Each bad recipe is one line naming the field, before the run folder exists."""
    assert_one_line_error(*_train(tmp_path, trainer_cache, recipe=tiny_recipe(**change)), *needles)
    assert not (tmp_path / "run").exists()


def test_a_good_run_after_bad_recipes(trainer_cache, tmp_path):
    """Refused recipes leave nothing in --out that stops the corrected run."""
    for change in ({"batch_size": "4"}, {"chunk_size": 0}, {"precision": "fp16"}):
        code, _ = _train(tmp_path, trainer_cache, recipe=tiny_recipe(**change))
        assert code == 1 and not (tmp_path / "run").exists()
    code, stderr = _train(tmp_path, trainer_cache)
    assert code == 0, stderr
    assert (tmp_path / "run" / "policy.safetensors").is_file()


def test_non_finite_loss_stops_the_run(trainer_cache, tmp_path, monkeypatch):
    """A NaN loss at step 3 stops the run with one line: the checkpoint of step 2 stays, the NaN
    step is never applied to it, and no policy.safetensors is written. The same run then resumes."""
    import torch

    import trainer.train
    from trainer.checkpoint import latest_checkpoint, read_state

    real = trainer.train.gated_distillation_sum
    calls = []

    def nan_at_third_step(*args, **kwargs):
        calls.append(1)
        loss = real(*args, **kwargs)
        return loss * torch.nan if len(calls) == 3 else loss

    monkeypatch.setattr(trainer.train, "gated_distillation_sum", nan_at_third_step)
    recipe = tiny_recipe(stage1_steps=4, stage2_steps=0, checkpoint_every=2)
    assert_one_line_error(
        *_train(tmp_path, trainer_cache, recipe=recipe), "step 3", "non-finite", "distillation loss nan", "no policy was written"
    )
    kept = latest_checkpoint(tmp_path / "run")
    assert kept is not None and read_state(kept)["global_step"] == 2
    assert not (tmp_path / "run" / "policy.safetensors").exists()
    assert all(torch.isfinite(t).all() for t in _weights(kept).values())
    monkeypatch.setattr(trainer.train, "gated_distillation_sum", real)
    code, stderr = _train(tmp_path, trainer_cache, "--resume", recipe=recipe)
    assert code == 0, stderr
    assert (tmp_path / "run" / "policy.safetensors").exists()


def _weights(checkpoint) -> dict:
    from safetensors.torch import load_file

    return {k: v for f in checkpoint.glob("*.safetensors") for k, v in load_file(f).items()}


def test_pi0_without_pretrained_weights(trainer_cache, tmp_path):
    assert_one_line_error(*_train(tmp_path, trainer_cache, recipe=tiny_recipe(policy="pi0")), "--pretrained")


def test_resume_with_another_recipe(trainer_cache, tmp_path):
    code, stderr = _train(tmp_path, trainer_cache)
    assert code == 0, stderr
    assert_one_line_error(
        *_train(tmp_path, trainer_cache, "--resume", recipe=tiny_recipe(stage1_steps=1, stage2_steps=0, seed=5)), "cannot resume", "seed"
    )

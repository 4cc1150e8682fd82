"""policy.safetensors holds everything to act, and a file that cannot be loaded is one error line:
through `load_policy` (a G3VLAError) and through `g3vla-serve` (one `error: ...` line, exit 1)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from support.cli import assert_one_line_error
from support.serving import train_tiny
from support.trainer import synthetic_cache

from cache_schemas.errors import G3VLAError
from serving.cli import main as serve_cli
from trainer.inference import load_policy
from trainer.policy_file import read_policy_file


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, synthetic_dataset):
    return train_tiny(synthetic_cache(tmp_path_factory, synthetic_dataset), tmp_path_factory.mktemp("policy_file") / "run")


@pytest.mark.slow
def test_the_file_holds_everything_to_act(run_dir):
    meta = read_policy_file(run_dir).metadata
    assert (meta["format"], meta["format_version"], meta["policy"]) == ("g3vla_policy", 1, "small")
    assert meta["recipe"]["name"] == "tiny_test" and meta["tokenizer"] == {"name": "bytes", "max_length": 24}
    spec = meta["data_spec"]
    assert spec["cameras"] == ["front", "side"] and (spec["state_dim"], spec["action_dim"], spec["chunk_size"], spec["image_size"]) == (
        8,
        7,
        4,
        224,
    )
    # The synthetic dataset stores the pinhole view rotated 180 degrees and the cache keeps it so.
    assert meta["image"]["cameras"]["front"] == {"cache_from_pinhole": "rot180", "handedness": 1}
    assert len(meta["normalisation"]["observation.state"]["mean"]) == 8 and len(meta["normalisation"]["action"]["std"]) == 7
    policy = load_policy(run_dir, "cpu")
    assert policy.metadata["cameras"] == ["front", "side"] and policy.metadata["action_horizon"] == 4
    assert not any(k.startswith("point_head.") for k in read_policy_file(run_dir).tensors)


def test_a_checkpoints_policy_is_the_runs_own_export(run_dir, tmp_path):
    """One export (trainer.train.save_policy): the policy file of the run's last checkpoint, as the
    experiment writes one to evaluate a run part-way, is the file the run's end wrote: the same header
    and the same tensor bytes (safetensors writes its metadata keys in a per-process order, so the
    header's bytes may be ordered differently)."""
    from trainer.recipe import recipe_from_dict
    from trainer.train import TrainRunConfig, checkpoint_policy

    meta = read_policy_file(run_dir).metadata  # the run's recipe and cache; train_tiny trains 2 steps
    run = TrainRunConfig(cache=Path(meta["trained_on"]["cache"]), out=run_dir, recipe=recipe_from_dict(meta["recipe"]))
    out = checkpoint_policy(run, 2, tmp_path / "policies" / "last.safetensors")
    assert _header_and_data(out) == _header_and_data(run_dir / "policy.safetensors")
    with pytest.raises(G3VLAError, match="has no checkpoint at step 1000"):
        checkpoint_policy(run, 1000, tmp_path / "never.safetensors")


def _header_and_data(path: Path) -> tuple[dict, bytes]:
    """A safetensors file as its parsed header and its data bytes."""
    raw = path.read_bytes()
    size = int.from_bytes(raw[:8], "little")
    return json.loads(raw[8 : 8 + size]), raw[8 + size :]


def _rewritten(run_dir, tmp_path, edit) -> str:
    path = run_dir / "policy.safetensors"
    with safe_open(str(path), "pt") as f:
        raw = dict(f.metadata())
    out = tmp_path / "policy.safetensors"
    save_file(load_file(str(path)), str(out), metadata=edit(raw))
    return str(out)


def _other_version(raw: dict) -> dict:
    meta = json.loads(raw["g3vla"])
    meta["format_version"] = 2
    return {**raw, "g3vla": json.dumps(meta)}


def _truncated(run_dir, tmp_path) -> str:
    data = (run_dir / "policy.safetensors").read_bytes()
    out = tmp_path / "policy.safetensors"
    out.write_bytes(data[: len(data) // 2])
    return str(out)


CASES = {
    "no such path": (lambda run_dir, tmp_path: str(tmp_path / "nothing"), "no policy at"),
    "run folder without a policy": (lambda run_dir, tmp_path: str(tmp_path), "holds no policy.safetensors"),
    "truncated": (_truncated, "not a readable safetensors file"),
    "not safetensors": (
        lambda run_dir, tmp_path: (tmp_path / "p.safetensors").write_text("hello") and str(tmp_path / "p.safetensors"),
        "not a readable safetensors file",
    ),
    "no metadata": (lambda run_dir, tmp_path: _rewritten(run_dir, tmp_path, lambda raw: {}), "has no g3vla policy metadata"),
    "another format version": (
        lambda run_dir, tmp_path: _rewritten(run_dir, tmp_path, _other_version),
        "version 2; this tool reads 'g3vla_policy' version 1",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_an_unusable_policy_file_is_one_error_line(run_dir, tmp_path, case):
    make, needle = CASES[case]
    path = make(run_dir, tmp_path)
    with pytest.raises(G3VLAError, match=needle.replace("(", r"\(")):
        load_policy(path, "cpu")
    result = CliRunner().invoke(serve_cli, ["--policy", path, "--port", "0"])
    assert_one_line_error(result.exit_code, result.stderr, needle)


def test_a_good_copy_still_loads(run_dir, tmp_path):
    """The cases above fail for their own reason: the same file, copied whole, loads."""
    shutil.copy(run_dir / "policy.safetensors", tmp_path / "policy.safetensors")
    assert load_policy(tmp_path, "cpu").metadata["state_dim"] == 8


def test_a_registered_name_is_its_loader_and_anything_else_a_run_folder(monkeypatch, tmp_path):
    from serving.cli import POLICY_LOADERS, load

    marker = object()
    monkeypatch.setitem(POLICY_LOADERS, "fixed", lambda device: (marker, device))
    assert load("fixed", "cuda") == (marker, "cuda")
    with pytest.raises(G3VLAError, match="no policy at"):
        load(str(tmp_path / "fixed"), "cpu")

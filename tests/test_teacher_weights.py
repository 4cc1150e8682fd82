"""What the learned teachers share about their weights (teacher/weights.py): where a checkpoint
comes from, the one line a user gets when it cannot be had, seeded random weights, and the
licence the audit flags."""

from __future__ import annotations

import pytest
import torch
from click.testing import CliRunner
from support.builds import build_cache
from support.cli import assert_one_line_error

from cache_schemas.camera import ImageTransform
from cache_schemas.format import ATTRS_KEY, open_cache
from diagnostics.audit import audit_cache, format_report
from pipeline.cli import main
from teacher.weights import CheckpointError, parse_hub, resolve_checkpoint, spread_init_


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("hf://yyfz233/Pi3X", ("yyfz233/Pi3X", None)),
        ("hf://depth-anything/DA3-BASE@2a1b3c", ("depth-anything/DA3-BASE", "2a1b3c")),
        ("/models/model.safetensors", None),
        ("hf_models/model.pt", None),
    ],
)
def test_hub_names(text, expected):
    assert parse_hub(text) == expected


@pytest.mark.parametrize("text", ["hf://Pi3X", "hf://a/b/c", "hf:///b", "hf://a/"])
def test_a_malformed_hub_name_is_refused(text):
    with pytest.raises(CheckpointError, match=r"expected hf://ORG/NAME\[@REVISION\]"):
        parse_hub(text)


def test_a_hub_snapshot_folder_names_its_repo(tmp_path):
    snapshot = tmp_path / "hub" / "models--Ruicheng--moge-2-vits-normal" / "snapshots" / "0123abcd"
    snapshot.mkdir(parents=True)
    (snapshot / "model.pt").write_bytes(b"x")
    for given in (snapshot, snapshot / "model.pt"):
        found = resolve_checkpoint(given, "moge2", ("model.pt",))
        assert (found.repo_id, found.revision) == ("Ruicheng/moge-2-vits-normal", "0123abcd")
        assert found.file("model.pt") == snapshot / "model.pt"
    plain = resolve_checkpoint(snapshot / "model.pt", "moge2", ("model.pt",))
    assert plain.path.is_file()
    other = tmp_path / "elsewhere.pt"
    other.write_bytes(b"x")
    assert resolve_checkpoint(other, "moge2", ("model.pt",)).repo_id is None
    with pytest.raises(CheckpointError, match="moge2 checkpoint not found"):
        resolve_checkpoint(tmp_path / "absent.pt", "moge2", ("model.pt",))


@pytest.fixture(scope="module")
def dataset(synthetic_dataset):
    return synthetic_dataset(ImageTransform.NONE)


def test_a_hub_checkpoint_without_a_network_is_one_line_saying_how_to_fetch_it(tmp_path, dataset, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # as on a machine without a network, without waiting for its timeout
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    result = CliRunner().invoke(
        main,
        [
            "build",
            "--dataset",
            str(dataset[0]),
            "--profile",
            str(dataset[1]),
            "--teacher",
            "pi3x",
            "--checkpoint",
            "hf://yyfz233/Pi3X",
            "--out",
            str(tmp_path / "c"),
            "--quiet",
            "--executor",
            "serial",
        ],
    )
    assert_one_line_error(
        result.exit_code,
        result.stderr,
        "cannot download hf://yyfz233/Pi3X",
        "run `hf download yyfz233/Pi3X model.safetensors --local-dir DIR` and pass --checkpoint DIR",
    )
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize(
    ("teacher", "args", "needle"),
    [
        ("pi3x", ["--random-init", "--da3-resolution", "224"], "--da3-resolution only applies to the da3 teacher"),
        ("da3", ["--random-init", "--moge2-num-tokens", "400"], "--moge2-num-tokens only applies to the moge2 teacher"),
        ("sim_depth", ["--random-init"], "--random-init only applies to the pi3x or da3 or moge2 teacher"),
        # A size past any sane run is refused before a frame is read, not at the first forward pass's out-of-memory.
        (
            "da3",
            ["--random-init", "--da3-resolution", "14000000000"],
            "--da3-resolution must be at most 2016 (4 times upstream's 504), got 14000000000",
        ),
        (
            "moge2",
            ["--random-init", "--moge2-num-tokens", "1000000000000"],
            "--moge2-num-tokens must be at most 57600 (16 times the released models' 3600), got 1000000000000",
        ),
    ],
)
def test_an_option_of_another_teacher_or_out_of_range(tmp_path, dataset, teacher, args, needle):
    result = CliRunner().invoke(
        main,
        [
            "build",
            "--dataset",
            str(dataset[0]),
            "--profile",
            str(dataset[1]),
            "--teacher",
            teacher,
            *args,
            "--out",
            str(tmp_path / "c"),
            "--quiet",
            "--executor",
            "serial",
        ],
    )
    assert_one_line_error(result.exit_code, result.stderr, needle)
    assert not (tmp_path / "c").exists()


def test_spread_init_leaves_no_parameter_at_its_default_and_follows_its_seed():
    def net() -> torch.nn.Module:
        return torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3), torch.nn.LayerNorm(8), torch.nn.Linear(8, 4))

    a, b, c = spread_init_(net(), 0), spread_init_(net(), 0), spread_init_(net(), 1)
    for (name, p), q, r in zip(a.named_parameters(), b.parameters(), c.parameters(), strict=True):
        assert torch.equal(p, q) and not torch.equal(p, r), name
        assert not torch.any(p == 0) and not torch.any(p == 1), name
        assert p.std() > 0.05, name  # a spread that moves the output, not a rounding of zero
    norm = a[1]
    assert abs(float(norm.weight.detach().mean()) - 1) < 0.2 and abs(float(norm.bias.detach().mean())) < 0.2  # scales near 1, shifts near 0


def test_the_audit_flags_non_commercial_weights(tmp_path, dataset):
    out = tmp_path / "cache"
    build_cache(dataset[0], out, dataset[1])
    cache = open_cache(out, mode="r+")
    assert "NON-COMMERCIAL" not in format_report(audit_cache(cache))
    attrs = dict(cache.attrs)
    attrs["teacher"] = {**attrs["teacher"], "licence": "CC-BY-NC-4.0", "repo_id": "yyfz233/Pi3X"}
    cache.group.attrs[ATTRS_KEY] = attrs
    report = audit_cache(open_cache(out))
    assert report["non_commercial_teacher"]
    assert "NON-COMMERCIAL WEIGHTS: the teacher's weights are CC-BY-NC-4.0 (yyfz233/Pi3X)" in format_report(report)

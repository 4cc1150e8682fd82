"""A damaged cache: for each array and each way a shard file gets damaged (truncated, bytes flipped
inside a chunk's payload, bytes flipped inside the shard index, deleted, replaced by the same shard
of another cache), `verify` names exactly the damaged shard, the trainer's reader and the audit stop
with one line naming the cache, the array, the shard and the repair command, and `build --repair`
restores the original bytes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner
from support.builds import build_cache, cache_digest
from support.cache_damage import DAMAGES, damage, shard_path
from support.cli import assert_one_line_error, run_cli
from support.trainer import tiny_recipe, write_recipe

from cache_schemas.camera import ImageTransform
from cache_schemas.checksums import CHECKSUMS
from cache_schemas.errors import DamagedCacheError
from cache_schemas.format import LOCK_FILE
from diagnostics.verify import damaged_shards, is_sound, verify_cache
from pipeline.cli import main as cache_cli
from trainer.data import CacheTrainingDataset

ARRAYS = ("targets", "rgb", "K", "c2w", "valid", "episode_index", "frame_index", CHECKSUMS)
SHARD = 5  # rows 20-23: episode 0 in the reference, episode 1 in the foreign cache


@pytest.fixture(scope="module")
def reference(long_reference):
    return long_reference


@pytest.fixture(scope="module")
def foreign(synthetic_dataset, tmp_path_factory) -> Path:
    """Another cache of the same length and shard size, from another dataset."""
    root, profile = synthetic_dataset(ImageTransform.ROT180, episodes=3, frames=20)
    out = tmp_path_factory.mktemp("foreign") / "cache"
    build_cache(root, out, profile)
    return out


def _copy(reference: tuple[Path, dict], dest: Path) -> Path:
    shutil.copytree(reference[0], dest, ignore=shutil.ignore_patterns(LOCK_FILE))
    return dest


def _same_file(a: Path, b: Path, array: str, shard: int) -> bool:
    return shard_path(a, array, shard).read_bytes() == shard_path(b, array, shard).read_bytes()


def test_an_intact_cache_verifies(reference):
    report = verify_cache(reference[0], progress=False)
    assert is_sound(report) and report["frames_checked"] == 60, report


@pytest.mark.slow
@pytest.mark.parametrize("how", DAMAGES)
@pytest.mark.parametrize("array", ARRAYS)
def test_damage_is_found_and_named(array, how, reference, foreign, tmp_path):
    cache = _copy(reference, tmp_path / "cache")
    if how == "foreign" and _same_file(cache, foreign, array, SHARD):
        pytest.skip(f"'{array}' shard {SHARD} is the same bytes in both caches: copying it in damages nothing")
    damage(cache, array, SHARD, how, other=foreign)

    report = verify_cache(cache, progress=False)
    assert damaged_shards(report) == [SHARD], report["damaged"]
    assert not is_sound(report)

    # The trainer's reader: every row of the cache, as training reads them.
    with pytest.raises(DamagedCacheError) as caught:
        data = CacheTrainingDataset(cache, chunk_size=4)
        for start in range(0, len(data), 8):
            data.__getitems__(list(range(start, min(start + 8, len(data)))))
    _assert_names_the_damage(str(caught.value), cache, SHARD)

    if array != "rgb":  # the audit reads no rgb
        result = CliRunner().invoke(cache_cli, ["audit", str(cache)])
        assert_one_line_error(result.exit_code, result.stderr, f"shard {SHARD}", "--repair", str(cache))


def _assert_names_the_damage(message: str, cache: Path, shard: int) -> None:
    assert "\n" not in message and str(cache) in message and f"shard {shard}" in message, message
    assert "g3vla-cache build" in message and "--repair" in message, message


def test_verify_cli_exit_status_and_json(reference, tmp_path):
    cache = _copy(reference, tmp_path / "cache")
    assert run_cli("verify", cache, "--quiet").returncode == 0
    damage(cache, "targets", 2, "flip_payload")
    damage(cache, "K", 9, "delete")
    proc = run_cli("verify", cache, "--quiet", "--json", check=False)
    assert proc.returncode == 1
    report = json.loads(proc.stdout)
    assert sorted(report["damaged"]) == ["2", "9"] and report["frames_per_s"] > 0
    assert_one_line_error(proc.returncode, proc.stderr, "damaged shards 2, 9", "--repair")


def test_a_damaged_done_mark_is_reported(reference, tmp_path):
    """A done mark that is neither 0 nor 1; a deleted mark makes the shard merely not done."""
    import zarr

    cache = _copy(reference, tmp_path / "cache")
    marks = zarr.open_array(zarr.storage.LocalStore(cache / "shard_done"), mode="r+")
    marks[3] = 7
    (cache / "shard_done" / "c" / "11").unlink()
    report = verify_cache(cache, progress=False)
    assert damaged_shards(report) == [3] and report["not_done"] == [11]


def test_the_trainer_stops_with_one_line_in_a_loader_worker(reference, tmp_path):
    """Damage read in a DataLoader worker process reaches the user as the same one line."""
    from trainer.cli import main as train_cli

    cache = _copy(reference, tmp_path / "cache")
    for shard in range(1, 15):  # every shard but the first, which the reader checks on opening
        damage(cache, "targets", shard, "flip_payload")
    recipe = write_recipe(tmp_path / "recipe.json", tiny_recipe(stage1_steps=2, stage2_steps=0, workers=1))
    args = ["--cache", str(cache), "--recipe", str(recipe), "--out", str(tmp_path / "run"), "--threads", "1", "--quiet"]
    result = CliRunner().invoke(train_cli, args)
    assert_one_line_error(result.exit_code, result.stderr, "array 'targets'", "is damaged", "--repair", str(cache))
    assert not (tmp_path / "run" / "policy.safetensors").exists()


@pytest.mark.slow
def test_repair_restores_the_original_bytes(reference, foreign, tmp_path):
    """Every (array, damage) pair at once, each on its own shard file; `build --repair` rebuilds
    exactly the damaged shards. Compared: every file of the cache (each array's shard files and
    metadata, the checksum table, the done marks), except the root attributes' creation time."""
    cache = _copy(reference, tmp_path / "cache")
    expected: set[int] = set()
    for k, how in enumerate(DAMAGES):
        for a, array in enumerate(ARRAYS):
            shard = (k * len(ARRAYS) + a) % 15
            if how == "foreign" and _same_file(cache, foreign, array, shard):
                continue
            damage(cache, array, shard, how, other=foreign)
            expected.add(shard)
    assert set(damaged_shards(verify_cache(cache, progress=False))) == expected
    result = _repair(cache)
    assert result.exit_code == 0, result.output
    assert f"rebuilding damaged shards {sorted(expected)}" in result.stderr
    assert cache_digest(cache) == reference[1]
    assert is_sound(verify_cache(cache, progress=False))


def test_repair_of_a_sound_cache_changes_nothing(reference, tmp_path):
    cache = _copy(reference, tmp_path / "cache")
    result = _repair(cache)
    assert result.exit_code == 0, result.output
    assert "rebuilding damaged shards none" in result.stderr and "resuming: 15 of 15" in result.stderr
    assert cache_digest(cache) == reference[1]


def _repair(cache: Path):
    """`build --repair` with the options of the cache's build (the synthetic dataset's profile)."""
    dataset = Path(json.loads((cache / "zarr.json").read_text())["attributes"]["g3vla_cache"]["dataset"]["root"])
    args = [
        "build",
        "--dataset",
        str(dataset),
        "--profile",
        str(dataset.parent / "profile.json"),
        "--out",
        str(cache),
        "--shard-size",
        "4",
        "--quiet",
        "--repair",
        "--executor",
        "serial",
    ]
    return CliRunner().invoke(cache_cli, args)


def test_a_foreign_shard_copied_in_with_its_checksums_and_seal(reference, foreign, tmp_path):
    """Another cache's shard files of every array, its checksum-table rows and its seal, all
    copied in: each checks out by its own crc32c and the table, but the seal was made with the
    other cache's key. Verify names that shard, and a repair rebuilds it to the original bytes."""
    from cache_schemas.checksums import SEALS

    cache = _copy(reference, tmp_path / "cache")
    for array in ARRAYS:
        damage(cache, array, SHARD, "foreign", other=foreign)
    shutil.copyfile(foreign / SEALS / "c" / str(SHARD), cache / SEALS / "c" / str(SHARD))
    report = verify_cache(cache, progress=False)
    assert damaged_shards(report) == [SHARD], report["damaged"]
    assert any(SEALS in p and "another cache" in p for p in report["damaged"][str(SHARD)]), report["damaged"]
    result = _repair(cache)
    assert result.exit_code == 0 and f"rebuilding damaged shards [{SHARD}]" in result.stderr, result.output
    assert cache_digest(cache) == reference[1]


def test_a_cache_without_seals_is_sound_and_says_what_it_cannot_check(reference, tmp_path):
    from cache_schemas.checksums import SEALS

    cache = _copy(reference, tmp_path / "cache")
    shutil.rmtree(cache / SEALS)
    report = verify_cache(cache, progress=False)
    assert is_sound(report) and report["unchecked"] and "predates shard seals" in report["unchecked"][0]

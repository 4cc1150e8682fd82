"""Bad input: each case is one clear `error:` line, exit status 1, and nothing half-written that a
later step could take for good data."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from support.cli import assert_one_line_error, invoke_build

from cache_schemas.camera import ImageTransform
from cache_schemas.format import open_cache
from pipeline.cli import main
from teacher.base import TeacherBatch
from teacher.sim_depth import SimDepthTeacher


@pytest.fixture(scope="module")
def dataset(synthetic_dataset):
    return synthetic_dataset(ImageTransform.ROT180)


def _profile(tmp_path, dataset, **camera_changes) -> str:
    data = json.loads(dataset[1].read_text())
    data["cameras"][0].update(camera_changes)
    path = tmp_path / "profile.json"
    path.write_text(json.dumps(data))
    return str(path)


def test_unknown_dataset_name(tmp_path):
    assert_one_line_error(*invoke_build("--dataset", "no_such_dataset", "--out", tmp_path / "c"), "unknown dataset 'no_such_dataset'")
    assert not (tmp_path / "c").exists()


def test_missing_camera_key(tmp_path, dataset):
    profile = _profile(tmp_path, dataset, rgb_key="observation.images.nope")
    assert_one_line_error(
        *invoke_build("--dataset", dataset[0], "--profile", profile, "--out", tmp_path / "c"),
        "observation.images.nope",
        "not in the dataset",
    )
    assert not (tmp_path / "c").exists()


@pytest.mark.slow
def test_unknown_camera_name(tmp_path, dataset):
    assert_one_line_error(
        *invoke_build("--dataset", dataset[0], "--profile", dataset[1], "--cameras", "front,top", "--out", tmp_path / "c"), "top"
    )


def _reflection() -> list:
    pose = np.eye(4)
    pose[0, 0] = -1.0  # orthonormal, det -1: a flipped x axis
    return pose.tolist()


def _K(fx: float, cx: float = 64.0) -> list:
    return [[fx, 0, cx], [0, abs(fx) or 100, 64], [0, 0, 1]]


# Camera changes of the synthetic profile (128 x 128 images) and what the one error line names.
BAD_PROFILES = {
    "no intrinsics": ({"intrinsics_key": None}, ["camera 'front' has no intrinsics"]),
    "non-finite K": ({"intrinsics_key": None, "fixed_K": _K(float("nan"))}, ["fixed_K[0][0]", "finite number", "nan"]),
    "singular K": ({"intrinsics_key": None, "fixed_K": _K(0.0)}, ["fx > 0"]),
    "focal of 1e-30": ({"intrinsics_key": None, "fixed_K": _K(1e-30)}, ["focal lengths", "128x128", "wrong units"]),
    "principal point outside": ({"intrinsics_key": None, "fixed_K": _K(100.0, cx=500.0)}, ["principal point is outside"]),
    "pose not rigid": ({"extrinsics_key": None, "fixed_c2w": (2 * np.eye(4) - np.diag([0, 0, 0, 1])).tolist()}, ["not a rigid transform"]),
    "pose a reflection": ({"extrinsics_key": None, "fixed_c2w": _reflection()}, ["det -1", "reflection"]),
    "two calibration sources": ({"fixed_K": _K(100.0)}, ["more than one calibration source", "intrinsics_key, extrinsics_key, fixed_K"]),
    "depth_key names an RGB video": (
        {"depth_key": "observation.images.front"},
        ["depth_key 'observation.images.front' is not a depth map"],
    ),
    "unknown transform": ({"stored_from_pinhole": "rot90"}, ["stored_from_pinhole", "'rot180'", '"rot90"']),
    "unknown pose_axes": ({"pose_axes": "gl"}, ["pose_axes", "'opencv' or 'opengl'"]),
    "unknown pixel_centre": ({"pixel_centre": 0.25}, ["pixel_centre", "0.5 or 0.0", "0.25"]),
    "unknown key": ({"intrinsic_key": "x"}, ["cameras[0]: unknown key 'intrinsic_key'", "known: name, rgb_key"]),
    "a number for a key": ({"rgb_key": 3}, ["cameras[0]: rgb_key: input should be a valid string"]),
}


@pytest.mark.parametrize("case", list(BAD_PROFILES))
def test_bad_profile_is_one_line_before_anything_is_made(tmp_path, dataset, case):
    change, needles = BAD_PROFILES[case]
    out = tmp_path / "c"
    assert_one_line_error(
        *invoke_build("--dataset", dataset[0], "--profile", _profile(tmp_path, dataset, **change), "--out", out), *needles
    )
    assert not out.exists()


def test_a_camera_named_twice(tmp_path, dataset):
    data = json.loads(dataset[1].read_text())
    data["cameras"][1]["name"] = data["cameras"][0]["name"]
    (tmp_path / "profile.json").write_text(json.dumps(data))
    assert_one_line_error(
        *invoke_build("--dataset", dataset[0], "--profile", tmp_path / "profile.json", "--out", tmp_path / "c"),
        "camera name(s) front given more than once",
    )
    assert not (tmp_path / "c").exists()


@pytest.mark.slow
def test_a_good_build_after_bad_profiles(tmp_path, dataset):
    """Failed attempts leave nothing in --out that stops the corrected build."""
    out = tmp_path / "c"
    for case in ("focal of 1e-30", "pose a reflection", "depth_key names an RGB video"):
        code, _ = invoke_build("--dataset", dataset[0], "--profile", _profile(tmp_path, dataset, **BAD_PROFILES[case][0]), "--out", out)
        assert code == 1 and not out.exists()
    code, stderr = invoke_build("--dataset", dataset[0], "--profile", dataset[1], "--out", out)
    assert code == 0, stderr
    assert open_cache(out).is_complete()


def test_output_path_that_is_a_file(tmp_path, dataset):
    out = tmp_path / "c"
    out.write_text("not a cache")
    assert_one_line_error(*invoke_build("--dataset", dataset[0], "--profile", dataset[1], "--out", out), "is a file")
    assert out.read_text() == "not a cache"


@pytest.mark.slow
def test_cache_built_from_another_dataset(tmp_path, dataset, synthetic_dataset):
    other_root, other_profile = synthetic_dataset(ImageTransform.NONE)
    out = tmp_path / "c"
    code, stderr = invoke_build("--dataset", dataset[0], "--profile", dataset[1], "--out", out)
    assert code == 0, stderr
    before = (out / "zarr.json").read_bytes()
    assert_one_line_error(*invoke_build("--dataset", other_root, "--profile", other_profile, "--out", out), "built from another dataset")
    assert (out / "zarr.json").read_bytes() == before
    assert open_cache(out).is_complete()


def test_corrupt_video_file(tmp_path, dataset):
    root = tmp_path / "dataset"
    shutil.copytree(dataset[0], root)
    video = next((root / "videos" / "observation.images.side").rglob("*.mp4"))
    data = video.read_bytes()
    video.write_bytes(data[:100] + bytes(len(data) - 100))  # header kept, every frame zeroed
    out = tmp_path / "c"
    assert_one_line_error(
        *invoke_build("--dataset", root, "--profile", dataset[1], "--out", out), "cannot decode", "observation.images.side"
    )
    cache = open_cache(out, require_complete=False)
    assert not cache.done_mask().any(), "a shard whose video could not be decoded was marked done"


def test_truncated_video_file(tmp_path, dataset):
    root = tmp_path / "dataset"
    shutil.copytree(dataset[0], root)
    video = next((root / "videos" / "observation.depth.front").rglob("*.mp4"))
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 3])
    out = tmp_path / "c"
    assert_one_line_error(*invoke_build("--dataset", root, "--profile", dataset[1], "--out", out), "observation.depth.front")
    assert not open_cache(out, require_complete=False).done_mask().any()


def test_truncated_parquet(tmp_path, dataset):
    root = tmp_path / "dataset"
    shutil.copytree(dataset[0], root)
    parquet = next((root / "data").rglob("*.parquet"))
    parquet.write_bytes(parquet.read_bytes()[:200])
    assert_one_line_error(*invoke_build("--dataset", root, "--profile", dataset[1], "--out", tmp_path / "c"), "cannot open LeRobot dataset")
    assert not (tmp_path / "c").exists()


def test_cache_of_another_schema_version(tmp_path, dataset):
    out = tmp_path / "c"
    assert invoke_build("--dataset", dataset[0], "--profile", dataset[1], "--out", out)[0] == 0
    meta = json.loads((out / "zarr.json").read_text())
    meta["attributes"]["g3vla_cache"]["version"] = 3
    (out / "zarr.json").write_text(json.dumps(meta))
    result = CliRunner().invoke(main, ["audit", str(out)])
    assert_one_line_error(result.exit_code, result.stderr, "schema version 3")
    # A version 1 cache (no checksums) is refused with the command that rebuilds it.
    meta["attributes"]["g3vla_cache"]["version"] = 1
    (out / "zarr.json").write_text(json.dumps(meta))
    result = CliRunner().invoke(main, ["audit", str(out)])
    assert_one_line_error(result.exit_code, result.stderr, "format version 1", "no checksums", "g3vla-cache build")


def test_audit_of_a_path_that_is_no_cache(tmp_path):
    result = CliRunner().invoke(main, ["audit", str(tmp_path)])
    assert_one_line_error(result.exit_code, result.stderr, "not a Zarr v3 group")


def test_non_finite_and_zero_depth_are_gated_off_not_a_crash():
    depth = np.array([[[1.0, np.nan, 0.0, -1.0, np.inf, 2.0]]], np.float32)
    K = np.array([[[10.0, 0, 3], [0, 10.0, 0.5], [0, 0, 1]]])
    out = SimDepthTeacher().predict(TeacherBatch(np.zeros((1, 1, 1, 6, 3), np.uint8), K[None], depth[None], np.ones((1, 1), bool)))[:, 0]
    assert np.all(np.isfinite(out))
    gate = 1 / (1 + np.exp(-out[0, 3, 0])) > 0.1
    assert gate.tolist() == [True, False, False, False, False, True]
    np.testing.assert_allclose(out[0, 2, 0, [0, 5]], [0.0, np.log(2.0)], atol=1e-7)
    # An invalid view gates off everything, even valid depth.
    out = SimDepthTeacher().predict(TeacherBatch(np.zeros((1, 1, 1, 6, 3), np.uint8), K[None], depth[None], np.zeros((1, 1), bool)))[:, 0]
    assert np.all(1 / (1 + np.exp(-out[0, 3])) < 0.1)


@pytest.mark.parametrize(
    ("teacher", "needle"),
    [
        ("no_such_module:PLUGIN", "cannot load teacher 'no_such_module:PLUGIN': No module named 'no_such_module'"),
        ("os:path", "teacher 'os:path' is a module, not a TeacherPlugin"),
    ],
)
def test_a_teacher_by_import_path_that_is_no_plugin(tmp_path, dataset, teacher, needle):
    assert_one_line_error(
        *invoke_build("--dataset", dataset[0], "--profile", dataset[1], "--teacher", teacher, "--out", tmp_path / "c"), needle
    )
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--batch-size", "0"], "Invalid value for '--batch-size': 0 is not in the range x>=1"),
        (["--shard-size", "0"], "Invalid value for '--shard-size': 0 is not in the range x>=1"),
        (["--shard-size", "x"], "'x' is not a valid integer"),
        (["--shard-size", "100000000"], "needs"),
        (["--workers", "0"], "--workers"),
        (["--bogus"], "No such option '--bogus'"),
    ],
)
def test_bad_build_arguments_are_one_line_before_anything_is_made(tmp_path, dataset, args, needle):
    executor = "local" if "100000000" in args else "serial"  # the local executor's shards in flight live in /dev/shm
    result = CliRunner().invoke(
        main,
        [
            "build",
            "--dataset",
            str(dataset[0]),
            "--profile",
            str(dataset[1]),
            "--out",
            str(tmp_path / "c"),
            "--quiet",
            "--executor",
            executor,
            *args,
        ],
    )
    assert_one_line_error(result.exit_code, result.stderr, needle)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("device", "needle"),
    [("cuda", "--device cuda asked for, but this machine has no CUDA device"), ("gpu", "--device 'gpu' is not a device")],
)
def test_a_device_this_machine_lacks(tmp_path, dataset, device, needle):
    if device == "cuda":
        import torch

        if torch.cuda.is_available():
            pytest.skip("this machine has a CUDA device")
    for teacher in (["--teacher", "sim_depth"], ["--teacher", "pi3x", "--random-init"]):
        assert_one_line_error(
            *invoke_build("--dataset", dataset[0], "--profile", dataset[1], *teacher, "--device", device, "--out", tmp_path / "c"), needle
        )
        assert not (tmp_path / "c").exists()


@pytest.mark.parametrize(("plugin", "needle"), [("NAN_AT_ROW_5", "(a value nan)"), ("HUGE_AT_ROW_5", "(a value 1e+09)")])
def test_a_teacher_that_produces_non_finite_targets(tmp_path, dataset, plugin, needle):
    """Row 5 is in shard 1 (shards of 4): the build stops there with one line naming the row; the
    cache stays incomplete, so nothing downstream takes it, and what was written verifies."""
    out = tmp_path / "c"
    assert_one_line_error(
        *invoke_build(
            "--dataset",
            dataset[0],
            "--profile",
            dataset[1],
            "--teacher",
            f"support.nan_teacher:{plugin}",
            "--shard-size",
            "4",
            "--out",
            out,
        ),
        "dataset row 5, camera 'front'",
        "ray_x target is not finite in float16",
        needle,
        "shard 1 not written",
    )
    cache = open_cache(out, require_complete=False)
    assert not cache.is_complete() and not cache.done_mask()[1]
    result = CliRunner().invoke(main, ["verify", str(out), "--quiet"])
    assert "damaged shards none" in result.output + result.stderr


@pytest.mark.parametrize(
    "args", [["--episodes", "0"], ["--tasks", "libero_object:0", "--episodes-per-task", "0"], ["--workers", "0"], ["--max-steps", "0"]]
)
def test_recording_nothing_is_refused(tmp_path, args):
    result = CliRunner().invoke(main, ["record-libero", "--out", str(tmp_path / "d"), "--quiet", *args])
    assert_one_line_error(result.exit_code, result.stderr, "is not in the range x>=1")
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("value", "needle"), [("nan", "'--connect-timeout': nan is not a finite number"), ("-1", "-1.0 is not in the range 0<=x<=86400")]
)
def test_a_connect_timeout_that_is_no_duration_is_refused(tmp_path, value, needle):
    """NaN passes click's own range check, and a deadline of NaN is never reached: the client would retry forever."""
    from evaluation.cli import main as eval_main

    result = CliRunner().invoke(
        eval_main, ["libero", "--connect-timeout", value, "--suites", "libero_object", "--out", str(tmp_path / "e"), "--quiet"]
    )
    assert_one_line_error(result.exit_code, result.stderr, needle)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_a_float_option_that_is_not_finite_is_refused(tmp_path, value):
    """Every float option goes through FiniteFloatRange: the serving batch window and the build's GPUs per worker too."""
    from serving.cli import main as serve_main

    served = CliRunner().invoke(serve_main, ["--policy", "scripted", "--batch-window-ms", value])
    assert_one_line_error(served.exit_code, served.stderr, f"'--batch-window-ms': {value} is not a finite number")
    built = CliRunner().invoke(main, ["build", "--dataset", str(tmp_path), "--out", str(tmp_path / "c"), "--num-gpus-per-worker", value])
    assert_one_line_error(built.exit_code, built.stderr, f"'--num-gpus-per-worker': {value} is not a finite number")
    assert not (tmp_path / "c").exists()

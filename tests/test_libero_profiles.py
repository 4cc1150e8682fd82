"""The built-in LIBERO profiles against the simulator's truth: replicas of the public datasets'
layouts (tests/support/libero_replica.py), made from whole recorded episodes of libero_object and
libero_spatial, must give the caches that the recorder's own calibrated layout gives; the wrist
pose from the state must be the simulator's wrist camera; and bad input is one line.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from support.builds import build_cache
from support.cli import assert_one_line_error, invoke_build
from support.libero import LIBERO_STEPS
from support.libero_replica import DEPTH_KEYS, LAYOUTS, profile_with_depth, write_replica

from cache_schemas.fingerprint import profile_feature_keys
from cache_schemas.format import open_cache
from cache_schemas.profiles import DatasetProfile, builtin_folder, builtin_table_path, load_profile, recorder_profile
from diagnostics.audit import audit_cache, format_report

# The tests of the simulator (conftest marks them), processes or builds are slow (`make test-fast`
# leaves them out); one pytest-xdist worker runs the whole module, so its module fixtures are made once.
pytestmark = pytest.mark.xdist_group("test_libero_profiles")

REPLICA_FRAMES = LIBERO_STEPS  # per episode: every frame of the recording
# Test tolerances: K to 1e-4, position to 1e-4 m, rotation to 1e-4 rad: above float32 round-off, far below
# any convention error (a pixel-centre slip is 0.5 px, a wrong axis a whole rotation).
K_TOL, POSITION_TOL, ROTATION_TOL = 1e-4, 1e-4, 1e-4


@pytest.fixture(scope="module")
def libero_episodes(libero_dataset) -> Path:
    """The session's recording: two scripted episodes (libero_object, libero_spatial) in the
    recorder's layout."""
    return libero_dataset


def _columns(root: Path, keys: list[str]) -> dict[str, np.ndarray]:
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset("local/dataset", root=root, download_videos=False).hf_dataset.with_format("numpy").select_columns(keys)[:]


def _pose_errors(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (metres) and rotation (radians) differences of stacks of 4x4 poses. Poses mirrored
    alike have a proper relative rotation; a mirrored pose against an unmirrored one is infinitely far."""
    from scipy.spatial.transform import Rotation

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    relative = np.einsum("...ji,...jk->...ik", a[..., :3, :3], b[..., :3, :3]).reshape(-1, 3, 3)
    proper = np.linalg.det(relative) > 0
    angle = np.full(len(relative), np.inf)
    angle[proper] = Rotation.from_matrix(relative[proper]).magnitude()
    return np.linalg.norm(a[..., :3, 3] - b[..., :3, 3], axis=-1).ravel(), angle


def _camera(profile_name: str, camera: str):
    return next(c for c in load_profile(profile_name).cameras if c.name == camera)


def _suite_of(instruction: str) -> str:
    from cache_schemas.task_calibration import normalise_instruction

    per_task = _camera("libero_hub", "agentview").per_task
    return next(e.suite for e in per_task.entries if normalise_instruction(instruction) in map(normalise_instruction, e.instructions))


def test_hand_eye_wrist_pose_is_the_simulators_over_whole_episodes(libero_episodes):
    cols = _columns(libero_episodes, ["observation.state", "observation.calib.wrist.extrinsics", "episode_index", "task_index"])
    state = cols["observation.state"]
    truth = cols["observation.calib.wrist.extrinsics"].reshape(-1, 4, 4)
    position, rotation = _pose_errors(_camera("libero_hub", "wrist").hand_eye.c2w(state), truth)
    print(
        f"wrist pose from state vs simulator, {len(state)} frames: "
        f"position max {position.max():.2e} m, rotation max {rotation.max():.2e} rad"
    )
    assert position.max() < POSITION_TOL and rotation.max() < ROTATION_TOL
    # What the check covers: both suites, and the fingers closing and opening within each episode.
    import pandas as pd

    tasks = pd.read_parquet(libero_episodes / "meta" / "tasks.parquet")
    assert {_suite_of(t) for t in tasks.index} == {"libero_object", "libero_spatial"}
    for ep in np.unique(cols["episode_index"]):
        finger = state[cols["episode_index"] == ep, 6]
        assert np.ptp(finger) > 0.02, f"episode {ep}: the gripper barely moves"


@pytest.fixture(scope="module")
def reference_cache(libero_episodes, tmp_path_factory) -> Path:
    """The recorder layout's own calibration, its frames mirrored left-right as the public datasets'
    are (--output-transform flip_x), so a replica's cache must equal it."""
    out = tmp_path_factory.mktemp("reference") / "cache"
    build_cache(libero_episodes, out, shard_size=64, output_transform="flip_x")
    return out


@pytest.fixture(scope="module")
def replicas(libero_episodes, tmp_path_factory):
    """Factory: layout -> (replica root, its simulator-depth cache built through the built-in profile
    with the replica's depth keys added)."""
    made: dict[str, tuple[Path, Path]] = {}

    def make(layout: str) -> tuple[Path, Path]:
        if layout not in made:
            base = tmp_path_factory.mktemp(f"replica_{layout}")
            root = write_replica(libero_episodes, base / "dataset", layout, with_depth=True, frames_per_episode=REPLICA_FRAMES)
            out = base / "cache"
            build_cache(root, out, profile_with_depth(layout, base / "profile.json"), shard_size=64)
            made[layout] = (root, out)
        return made[layout]

    return make


def _matching_rows(reference, cache) -> np.ndarray:
    """Row of `reference` holding each row's (episode, frame) of `cache`."""

    def pairs(c):
        return zip(c.array("episode_index")[:].tolist(), c.array("frame_index")[:].tolist(), strict=True)

    at = {p: i for i, p in enumerate(pairs(reference))}
    return np.array([at[p] for p in pairs(cache)])


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_replica_cache_matches_the_recorder_cache_frame_by_frame(layout, replicas, reference_cache):
    root, path = replicas(layout)
    ref, rep = open_cache(reference_cache), open_cache(path)
    rows = _matching_rows(ref, rep)
    assert rep.num_frames == 2 * REPLICA_FRAMES and ref.cameras == rep.cameras == ["agentview", "wrist"]
    K_err = np.abs(ref.array("K")[:][rows] - rep.array("K")[:]).max()
    position, rotation = _pose_errors(ref.array("c2w")[:][rows], rep.array("c2w")[:])
    ref_rgb, rep_rgb = ref.array("rgb")[:][rows].astype(np.int16), rep.array("rgb")[:].astype(np.int16)
    rgb_err, mirrored_err = np.abs(ref_rgb - rep_rgb).mean(), np.abs(ref_rgb[..., ::-1] - rep_rgb).mean()
    print(
        f"{layout}: K {K_err:.1e}, position {position.max():.1e} m, rotation {rotation.max():.1e} rad, "
        f"rgb mean |diff| {rgb_err:.2f} (mirrored {mirrored_err:.1f})"
    )
    assert K_err < K_TOL and position.max() < POSITION_TOL and rotation.max() < ROTATION_TOL
    # The replica's frames went through a second lossy encoding; a wrong orientation is 10x worse.
    assert rgb_err < 3.0 and mirrored_err > 10 * rgb_err
    # The built-in profile by name (no depth keys) gives the same calibration as the file used here.
    from pipeline.sources.lerobot_source import LeRobotSource

    by_name = LeRobotSource(root, load_profile(layout)).read(0, rep.num_frames, with_depth=False)
    for v, cam in enumerate(rep.cameras):
        position, rotation = _pose_errors(
            _stored_pose(by_name.cameras[cam], rep.attrs["conventions"]["cameras"][cam]), rep.array("c2w")[:, v]
        )
        assert position.max() < POSITION_TOL and rotation.max() < ROTATION_TOL


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_a_replica_cache_trains_on_the_layouts_own_state_and_action(layout, replicas, tmp_path):
    """The trainer reads the state and action features the profile names (openpi's `state` and
    `actions`, LeRobot's `observation.state` and `action`), not fixed key names."""
    from support.trainer import run, tiny_recipe

    from trainer.data import CacheTrainingDataset

    root, path = replicas(layout)
    data = CacheTrainingDataset(path, chunk_size=4)
    raw = _columns(root, [LAYOUTS[layout]["state"], LAYOUTS[layout]["action"]])
    state, action = (raw[LAYOUTS[layout][k]].astype(np.float32) for k in ("state", "action"))
    np.testing.assert_allclose(data.state, data.transforms.states(state), atol=0)
    np.testing.assert_allclose(data.action, data.transforms.actions(action), atol=0)
    result = run(path, tmp_path / "run", tiny_recipe(stage1_steps=1, stage2_steps=1))
    assert result.finished and np.isfinite(result.records[-1]["loss"])


def _stored_pose(frames, convention: dict) -> np.ndarray:
    from cache_schemas.camera import ImageTransform, transform_camera

    h, w = frames.rgb.shape[1:3]
    return transform_camera(frames.K, frames.c2w, ImageTransform.parse(convention["cache_from_pinhole"]), w, h)[1]


def test_cache_records_and_audit_prints_the_calibrations_provenance(replicas):
    _, path = replicas("libero_hub")
    report = audit_cache(open_cache(path))
    table_sha = hashlib.sha256(builtin_table_path("libero_calibration").read_bytes()).hexdigest()
    profile = report["profile"]
    assert profile["name"] == "libero_hub" and profile["version"] == 1 and len(profile["sha256"]) == 64
    assert profile["cameras"]["agentview"] == {"calibration": "per_task", "table": "libero_calibration", "table_sha256": table_sha}
    assert profile["cameras"]["wrist"]["calibration"] == "hand_eye" and profile["cameras"]["wrist"]["table_sha256"] == table_sha
    text = format_report(report)
    assert "profile    libero_hub v1" in text and f"from table libero_calibration (sha256 {table_sha[:12]})" in text
    # The attributes hold the profile whole: it comes back from them and calibrates as the built-in one does.
    attrs = open_cache(path).attrs["dataset"]["profile"]
    again = DatasetProfile.from_attrs(attrs)
    assert json.loads(json.dumps(again.as_attrs())) == attrs
    builtin = load_profile("libero_hub")
    state = np.array([[0.1, -0.2, 1.0, 3.0, 0.1, -0.2, 0.03, -0.03]])
    np.testing.assert_array_equal(again.camera("wrist").hand_eye.c2w(state), builtin.camera("wrist").hand_eye.c2w(state))
    instruction = "pick up the ketchup and place it in the basket"
    np.testing.assert_array_equal(
        again.camera("agentview").per_task.lookup(instruction, 256, 256)[1],
        builtin.camera("agentview").per_task.lookup(instruction, 256, 256)[1],
    )


def test_audit_cross_view_agreement_passes_through_the_replica_profile(replicas):
    _, path = replicas("libero_hub")
    cross = audit_cache(open_cache(path))["cross_view"]
    print({pair: round(e["consistent_frames"], 3) for pair, e in cross.items()})
    assert set(cross) == {"agentview->wrist", "wrist->agentview"}
    assert all(e["consistent_frames"] >= 0.8 for e in cross.values())


# rot180: the stored frames taken for a 180-degree rotation of the pinhole view (the raw render
# treated as the identity); none: the stored frames taken for the pinhole view itself.
@pytest.mark.parametrize("wrong", ["rot180", "none"])
def test_audit_cross_view_agreement_fails_with_a_wrong_image_transform(wrong, replicas, tmp_path):
    root, _ = replicas("libero_hub")
    data = json.loads(profile_with_depth("libero_hub", tmp_path / "profile.json").read_text())
    for cam in data["cameras"]:
        cam["stored_from_pinhole"] = wrong
    (tmp_path / "profile.json").write_text(json.dumps(data))
    build_cache(root, tmp_path / "cache", tmp_path / "profile.json", shard_size=64)
    cross = audit_cache(open_cache(tmp_path / "cache"))["cross_view"]
    print(wrong, {pair: round(e["consistent_frames"], 3) for pair, e in cross.items()})
    assert all(e["consistent_frames"] <= 0.1 for e in cross.values())


@pytest.mark.slow
def test_fingerprint_covers_what_the_profiles_read():
    hub = profile_feature_keys(load_profile("libero_hub").as_attrs())
    assert hub == ["observation.images.image", "task_index", "observation.images.image2", "observation.state"]
    openpi = profile_feature_keys(load_profile("libero_openpi").as_attrs())
    assert openpi == ["image", "task_index", "wrist_image", "state"]
    # The recorder layout's keys (and so its caches' fingerprints) are what they were.
    features = {f"observation.{kind}.{cam}": {} for kind in ("images", "depth") for cam in ("agentview", "wrist")}
    features |= {f"observation.calib.{cam}.{k}": {} for cam in ("agentview", "wrist") for k in ("intrinsics", "extrinsics")}
    assert profile_feature_keys(recorder_profile(features).as_attrs()) == [
        f"observation.{kind}.{cam}" if kind != "calib" else f"observation.calib.{cam}.{part}"
        for cam in ("agentview", "wrist")
        for kind, part in (("images", None), ("depth", None), ("calib", "intrinsics"), ("calib", "extrinsics"))
    ]


@pytest.mark.parametrize("profile", ["libero_hub", "libero_openpi"])
def test_an_instruction_with_a_final_full_stop_finds_its_tasks_camera(profile):
    """The public datasets' task names and LIBERO's differ by a final full stop: every task the
    profile's agentview reaches is found under each of its names with a full stop, with its camera."""
    per_task = _camera(profile, "agentview").per_task
    reachable = [e for e in per_task.entries if e.suite in per_task.suites]
    assert reachable
    for entry in reachable:
        for instruction in entry.instructions:
            assert not instruction.endswith(".")
            _, c2w = per_task.lookup(instruction + ".", 256, 256)
            np.testing.assert_array_equal(c2w, entry.c2w)


# Bad input: one `error:` line, exit status 1, no cache folder left behind.


@pytest.fixture(scope="module")
def tiny_replica(libero_episodes, tmp_path_factory):
    """Factory: a 3-frames-per-episode hub replica whose task is `task` (None: the real instructions)."""
    made: dict = {}

    def make(task: str | None) -> Path:
        if task not in made:
            made[task] = write_replica(
                libero_episodes, tmp_path_factory.mktemp("tiny_replica") / "dataset", "libero_hub", frames_per_episode=3, task=task
            )
        return made[task]

    return make


def _hub_profile(tmp_path: Path, edit) -> Path:
    """The built-in libero_hub profile, edited by `edit(cameras by name)`, as a file."""
    data = json.loads((builtin_folder() / "libero_hub.json").read_text())
    edit({c["name"]: c for c in data["cameras"]})
    path = tmp_path / "profile.json"
    path.write_text(json.dumps(data))
    return path


def test_task_not_in_the_table(tiny_replica, tmp_path):
    root = tiny_replica("stack the three red blocks")
    assert_one_line_error(
        *invoke_build("--dataset", root, "--profile", "libero_hub", "--out", tmp_path / "c"),
        "'stack the three red blocks' is not in calibration table 'libero_calibration'",
    )
    assert not (tmp_path / "c").exists()


def test_task_ambiguous_across_suites(tiny_replica, tmp_path):
    root = tiny_replica(None)
    instruction = "pick up the ketchup and place it in the basket"  # the replica's libero_object task
    entry = {"instructions": [instruction], "K": [[309.0, 0, 128], [0, 309.0, 128], [0, 0, 1]]}
    tasks = [
        {**entry, "suite": "suite_a", "task_id": 0, "c2w": np.eye(4).tolist()},
        {**entry, "suite": "suite_b", "task_id": 3, "c2w": np.diag([1.0, -1, -1, 1]).tolist()},
    ]
    profile = _hub_profile(tmp_path, lambda cams: cams["agentview"].update(per_task={"tasks": tasks, "image_size": [256, 256]}))
    assert_one_line_error(
        *invoke_build("--dataset", root, "--profile", profile, "--out", tmp_path / "c"), "is ambiguous", "suite_a task 0, suite_b task 3"
    )
    assert not (tmp_path / "c").exists()


def test_state_too_short_for_the_hand_eye_slices(tiny_replica, tmp_path):
    profile = _hub_profile(tmp_path, lambda cams: cams["wrist"]["hand_eye"].update(axis_angle=[6, 9]))
    assert_one_line_error(
        *invoke_build("--dataset", tiny_replica(None), "--profile", profile, "--out", tmp_path / "c"),
        "'observation.state' has 8 entries",
        "needs 9",
    )
    assert not (tmp_path / "c").exists()


def test_unknown_profile_name(tiny_replica, tmp_path):
    assert_one_line_error(
        *invoke_build("--dataset", tiny_replica(None), "--profile", "libero_hubb", "--out", tmp_path / "c"),
        "unknown profile 'libero_hubb'",
        "libero_hub, libero_openpi",
    )
    assert not (tmp_path / "c").exists()


@pytest.mark.slow
def test_v2_dataset_names_lerobots_converter(tmp_path):
    """openpi's LIBERO copy is LeRobot format v2.0 (its meta/info.json as its converter writes it)."""
    root = tmp_path / "libero_v2"
    (root / "meta").mkdir(parents=True)
    info = {
        "codebase_version": "v2.0",
        "robot_type": "panda",
        "total_episodes": 1,
        "total_frames": 2,
        "total_tasks": 1,
        "fps": 10,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "features": {
            "image": {"dtype": "image", "shape": [256, 256, 3]},
            "wrist_image": {"dtype": "image", "shape": [256, 256, 3]},
            "state": {"dtype": "float32", "shape": [8]},
            "actions": {"dtype": "float32", "shape": [7]},
        },
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text(
        json.dumps({"task_index": 0, "task": "pick up the ketchup and place it in the basket"}) + "\n"
    )
    code, stderr = invoke_build("--dataset", root, "--profile", "libero_openpi", "--out", tmp_path / "c")
    assert_one_line_error(code, stderr, "LeRobot v2.0 dataset", "lerobot.scripts.convert_dataset_v21_to_v30", str(root))
    assert not (tmp_path / "c").exists()


def test_replica_has_no_calibration_and_public_keys(tiny_replica):
    """The replica is what the public datasets hold: their keys, an 8-dim state, no calibration."""
    features = json.loads((tiny_replica(None) / "meta" / "info.json").read_text())["features"]
    assert recorder_profile(features) is None
    assert not [k for k in features if "calib" in k or k in DEPTH_KEYS.values()]
    assert features["observation.state"]["shape"] == [8] and features["observation.images.image"]["dtype"] == "video"


@pytest.mark.slow
def test_resuming_with_another_profile_is_refused(synthetic_dataset, tmp_path):
    """A cache must not mix calibrations: a resumed build checks the profile (and its tables' hashes)."""
    from cache_schemas.camera import ImageTransform

    root, profile = synthetic_dataset(ImageTransform.ROT180)
    out = tmp_path / "c"
    assert invoke_build("--dataset", root, "--profile", profile, "--out", out, "--shard-size", "4")[0] == 0
    moved = tmp_path / "same.json"
    moved.write_text(profile.read_text())
    assert invoke_build("--dataset", root, "--profile", moved, "--out", out, "--shard-size", "4")[0] == 0  # its place does not matter
    data = json.loads(profile.read_text())
    data["version"] = 2
    changed = tmp_path / "changed.json"
    changed.write_text(json.dumps(data))
    assert_one_line_error(
        *invoke_build("--dataset", root, "--profile", changed, "--out", out, "--shard-size", "4"), "different build", "dataset profile"
    )

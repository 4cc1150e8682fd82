"""The LIBERO recorder against the real simulator: one short scripted episode, reopened through
LeRobot's own dataset class."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from support.cli import assert_one_line_error
from support.libero import LIBERO_SIZE, LIBERO_STEPS, LIBERO_SUITES

pytest.importorskip("libero")
pytest.importorskip("lerobot")

from cache_schemas.errors import DatasetError  # noqa: E402
from libero_sim import dataset_layout, episode_start, recording_plan, scripted_policy, scripted_rollout, simulator  # noqa: E402

SIZE = LIBERO_SIZE
REPO_ID = recording_plan.REPO_ID
# Vertical fields of view of LIBERO's cameras (the arena and robot XML files).
FOVY_DEG = {"agentview": 45.0, "wrist": 75.0}


@pytest.fixture(scope="session")
def recording(libero_recording: tuple[Path, list[dict]]) -> tuple[Path, list[dict]]:
    """The session's recording (two episodes) and the exact frames handed to LeRobot."""
    return libero_recording


def _episodes(frames: list[dict]) -> list[list[dict]]:
    """The frames of each episode (the two episodes are of different tasks)."""
    return [[f for f in frames if f["task"] == task] for task in dict.fromkeys(f["task"] for f in frames)]


@pytest.fixture(scope="session")
def dataset(recording: tuple[Path, list[dict]]):
    from lerobot.datasets import LeRobotDataset

    root, _ = recording
    return LeRobotDataset(REPO_ID, root=root, video_backend="pyav", depth_output_unit="m")


def test_layout_and_features(recording: tuple[Path, list[dict]]) -> None:
    root, frames = recording
    assert root.is_dir() and not root.with_name(root.name + ".partial").exists()
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["fps"] == dataset_layout.FPS == 20
    assert info["total_episodes"] == len(LIBERO_SUITES) and info["total_frames"] == len(frames) == len(LIBERO_SUITES) * LIBERO_STEPS
    features = info["features"]
    for camera in ("agentview", "wrist"):
        rgb, depth = features[f"observation.images.{camera}"], features[f"observation.depth.{camera}"]
        assert rgb["dtype"] == "video" and tuple(rgb["shape"]) == (SIZE, SIZE, 3)
        assert depth["dtype"] == "video" and tuple(depth["shape"]) == (SIZE, SIZE, 1)
        assert depth["info"]["is_depth_map"] is True and depth["info"]["depth_unit"] == "m"
        assert tuple(features[f"observation.calib.{camera}.intrinsics"]["shape"]) == (9,)
        assert tuple(features[f"observation.calib.{camera}.extrinsics"]["shape"]) == (16,)
    assert tuple(features["observation.state"]["shape"]) == (8,)
    assert tuple(features["action"]["shape"]) == (7,)


def test_each_episode_keeps_its_own_video_files(dataset) -> None:
    """The merge leaves each episode's mp4s as the recorder wrote them (no remux into shared files),
    and LeRobot's lookup finds each episode at the start of its own file."""
    episodes = dataset.meta.episodes
    for key in dataset.meta.video_keys:
        files = {(e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"]) for e in episodes}
        assert len(files) == len(episodes) == len(LIBERO_SUITES), key
        assert all(e[f"videos/{key}/from_timestamp"] == 0 for e in episodes), key


def test_frames_round_trip(recording: tuple[Path, list[dict]], dataset) -> None:
    _, frames = recording
    specs = episode_start.episode_schedule(LIBERO_SUITES, len(LIBERO_SUITES), seed=0)
    assert len(dataset) == len(frames)
    assert dataset.meta.depth_keys == ["observation.depth.agentview", "observation.depth.wrist"]
    for i in (0, len(frames) // 2, len(frames) - 1):
        item, sent = dataset[i], frames[i]
        spec = specs[list(dict.fromkeys(f["task"] for f in frames)).index(sent["task"])]  # episodes in schedule order
        assert item["task"] == sent["task"] == simulator.task_language(spec.suite, spec.task_id)
        np.testing.assert_array_equal(item["observation.state"].numpy(), sent["observation.state"])
        np.testing.assert_array_equal(item["action"].numpy(), sent["action"])
        for camera in ("agentview", "wrist"):
            rgb = item[f"observation.images.{camera}"].numpy().transpose(1, 2, 0) * 255.0
            assert rgb.shape == (SIZE, SIZE, 3)
            assert np.abs(rgb - sent[f"observation.images.{camera}"]).mean() < 6.0  # lossy AV1
            for kind in ("intrinsics", "extrinsics"):
                key = f"observation.calib.{camera}.{kind}"
                np.testing.assert_array_equal(item[key].numpy(), sent[key])


def test_depth_decodes_to_metres_within_quantisation(recording: tuple[Path, list[dict]], dataset) -> None:
    _, frames = recording
    for camera in ("agentview", "wrist"):
        key = f"observation.depth.{camera}"
        info = dataset.meta.features[key]["info"]
        lo, hi, shift = info["video.depth_min"], info["video.depth_max"], info["video.shift"]
        assert info["video.use_log"] is True
        log_step = (math.log(hi + shift) - math.log(lo + shift)) / 4095  # 12-bit codes
        for i in (0, len(frames) - 1):
            sent = frames[i][key][..., 0].astype(np.float64)
            got = dataset[i][key].numpy()[0].astype(np.float64)
            assert got.shape == (SIZE, SIZE)
            # Half a quantum of log(z + shift), mapped back to metres at each pixel's depth.
            allowed = (sent + shift) * (math.exp(log_step / 2) - 1) + 1e-5
            assert np.all(np.abs(got - sent) <= allowed), np.abs(got - sent).max()
            assert 0.01 < sent.min() and sent.max() < 10.0  # inside the quantiser's range


def test_calibration(recording: tuple[Path, list[dict]]) -> None:
    _, frames = recording
    for camera in ("agentview", "wrist"):
        Ks = np.stack([f[f"observation.calib.{camera}.intrinsics"] for f in frames]).reshape(-1, 3, 3)
        f_expected = 0.5 * SIZE / math.tan(math.radians(FOVY_DEG[camera]) / 2)
        np.testing.assert_allclose(Ks[:, 0, 0], f_expected, rtol=1e-6)
        np.testing.assert_allclose(Ks[:, 1, 1], f_expected, rtol=1e-6)
        np.testing.assert_allclose(Ks[:, :2, 2], SIZE / 2)  # +0.5 pixel-centre convention
        poses = np.stack([f[f"observation.calib.{camera}.extrinsics"] for f in frames]).reshape(-1, 4, 4)
        R = poses[:, :3, :3].astype(np.float64)
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
        np.testing.assert_array_equal(poses[:, 3], np.broadcast_to([0, 0, 0, 1], (len(poses), 4)))
        assert np.all(R[:, 2, 2] < -0.3)  # OpenCV z (viewing direction) points down at the scene
    for episode in _episodes(frames):
        agent = np.stack([f["observation.calib.agentview.extrinsics"] for f in episode])
        wrist = np.stack([f["observation.calib.wrist.extrinsics"] for f in episode])
        assert np.ptp(agent, axis=0).max() == 0  # fixed camera
        assert np.ptp(wrist[:, [3, 7, 11]], axis=0).max() > 0.02  # the wrist camera moves with the arm


def test_existing_root_is_refused(tmp_path: Path) -> None:
    (tmp_path / "ds").mkdir()
    with pytest.raises(DatasetError, match="exists"):
        with dataset_layout.partial_dataset(tmp_path / "ds", REPO_ID, SIZE):
            pass


def test_interrupted_recording_leaves_no_finished_folder(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    with pytest.raises(KeyboardInterrupt):
        with dataset_layout.partial_dataset(root, REPO_ID, SIZE):
            raise KeyboardInterrupt
    assert not root.exists() and (tmp_path / "ds.partial").is_dir()


def test_too_short_episodes_are_refused_before_anything_is_written(tmp_path: Path) -> None:
    # LeRobot's depth encoder cannot mux a video of 1 or 2 frames: refused up front, not after an
    # episode has been simulated.
    from click.testing import CliRunner

    from pipeline.cli import main

    result = CliRunner().invoke(
        main, ["record-libero", "--out", str(tmp_path / "ds"), "--max-steps", str(dataset_layout.MIN_EPISODE_FRAMES - 1)]
    )
    assert_one_line_error(result.exit_code, result.stderr, "--max-steps 2", "at least 3 frames")
    assert not any(tmp_path.iterdir())


def test_schedule_is_deterministic_and_cycles() -> None:
    suites = ("libero_object", "libero_spatial")
    a = episode_start.episode_schedule(suites, 25, seed=3)
    assert a == episode_start.episode_schedule(suites, 25, seed=3)
    assert a != episode_start.episode_schedule(suites, 25, seed=4)
    assert [s.suite for s in a[:4]] == ["libero_object", "libero_spatial"] * 2  # suites take turns
    assert len({(s.suite, s.task_id) for s in a[:20]}) == 20  # every task once before any repeats
    assert (a[20].suite, a[20].task_id) == (a[0].suite, a[0].task_id)
    assert a[20].init_index == (a[0].init_index + 1) % len(simulator.init_states(a[0].suite, a[0].task_id))


def test_pick_place_goals() -> None:
    goal = scripted_policy.pick_place_goal("libero_object", 0)
    assert goal == scripted_policy.PickPlaceGoal("in", "alphabet_soup_1", "basket_1", "basket_1_contain_region")
    goal = scripted_policy.pick_place_goal("libero_spatial", 0)
    assert goal == scripted_policy.PickPlaceGoal("on", "akita_black_bowl_1", "plate_1", None)
    assert scripted_policy.pick_place_goal("libero_goal", 0) is None  # "open the drawer"


def test_wrist_pose_is_sampled_with_the_robot_state(recording: tuple[Path, list[dict]]) -> None:
    """The wrist camera is bolted to the hand, so its pose in the recorded eef frame is constant.
    A pose read from the simulator after env.step instead of sampled with the observation drifts
    by the motion of the substeps in between (0.1-1 mm at the script's speeds)."""
    from robosuite.utils.transform_utils import axisangle2quat, quat2mat

    _, frames = recording
    offsets = []
    for f in frames:
        state = f["observation.state"].astype(np.float64)
        R_eef = quat2mat(axisangle2quat(state[3:6]))
        c2w = f["observation.calib.wrist.extrinsics"].reshape(4, 4).astype(np.float64)
        offsets.append(np.concatenate([R_eef.T @ (c2w[:3, 3] - state[:3]), (R_eef.T @ c2w[:3, :3]).ravel()]))
    assert np.ptp(np.stack(offsets), axis=0).max() < 2e-5
    for episode in _episodes(frames):
        assert np.ptp([f["observation.state"][:3] for f in episode], axis=0).max() > 0.02  # the arm did move


# The fresh-placement refusal: demonstrations must never start where the evaluation starts.
PLACED_TASK = ("libero_object", 0)


@pytest.fixture(scope="module")
def placing_env():
    """An offscreen env of PLACED_TASK, the kind the recorder places objects in, small (no frame is recorded)."""
    env = simulator.make_env(*PLACED_TASK, size=64)
    yield env
    env.close()


def test_a_fresh_placement_equal_to_a_packaged_init_state_is_refused(placing_env, tmp_path: Path, monkeypatch) -> None:
    """A placement sampler that replays the benchmark's init states (planted here in place of
    LIBERO's own, which never does) stops the recording, naming the init state, before a frame is
    recorded."""
    packaged = simulator.init_states(*PLACED_TASK)
    monkeypatch.setattr(scripted_rollout, "place_fresh", lambda env, env_seed, camera=None: env.set_init_state(packaged[3]))
    episode = recording_plan.Episode(*PLACED_TASK, slot=0, init_index=None)
    recorder = scripted_rollout.EpisodeRecorder(recording_plan.Recording(episodes=(episode,), max_steps=5, keep="all"), tmp_path / "parts")
    recorder.env, recorder.task = placing_env, PLACED_TASK  # the env it keeps for the task
    with pytest.raises(RuntimeError, match="is packaged init state 3"):
        recorder(episode)
    assert not (tmp_path / "parts").exists()


def test_fresh_placements_are_none_of_the_packaged_init_states(placing_env) -> None:
    """LIBERO's own sampler, seeded as the recorder seeds it, places the objects away from every
    packaged init state (by more than SAME_PLACEMENT_M for some object), so the refusal lets the
    recording through."""
    episode = recording_plan.Episode(*PLACED_TASK, slot=0, init_index=None)
    episode_start.place_fresh(placing_env, recording_plan.placement_seed(0, episode, attempt=0))
    assert episode_start.matching_init_state(placing_env, placing_env.get_sim_state(), *PLACED_TASK) is None


def test_a_task_named_twice_is_refused() -> None:
    with pytest.raises(DatasetError, match="names a task twice"):
        recording_plan.parse_tasks("libero_object:0,libero_object:1,libero_object:0")

"""Replaying LIBERO hdf5 demonstrations: the test writes its own demo file in LIBERO's layout from a
short scripted episode, replays it through `g3vla-cache replay-libero`, and compares with what the
episode itself observed."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from support.cli import assert_one_line_error

pytest.importorskip("libero")
pytest.importorskip("lerobot")
h5py = pytest.importorskip("h5py")

# These imports need libero, lerobot and h5py, so they come after the importorskip calls (skip, not fail, without them).
from cache_schemas.errors import DatasetError  # noqa: E402
from libero_sim import dataset_layout, episode_start, scripted_policy, scripted_rollout, simulator  # noqa: E402
from libero_sim import replay as libero_replay  # noqa: E402
from pipeline.cli import main  # noqa: E402
from pipeline.datasets import resolve_dataset  # noqa: E402

# The tests that build, record or run the simulator are slow; one pytest-xdist worker
# runs the whole module, so its module fixtures are made once.
pytestmark = pytest.mark.xdist_group("test_libero_replay")

SIZE = 128
STEPS = 20
SUITE, TASK_ID = "libero_object", 0


def write_demo_file(path: Path, bddl: Path, language: str, states: np.ndarray, actions: np.ndarray) -> None:
    """One demo in the layout of LIBERO's scripts/create_dataset.py output, with the author's
    machine's absolute BDDL path (as the released files have)."""
    foreign_bddl = f"/home/someone/LIBERO/libero/libero/bddl_files/{bddl.parent.name}/{bddl.name}"
    env_args = {
        "type": 1,
        "env_name": "Libero_Floor_Manipulation",
        "problem_name": "libero_floor_manipulation",
        "bddl_file": foreign_bddl,
        "env_kwargs": {"control_freq": 20},
    }
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = env_args["env_name"]
        data.attrs["problem_info"] = json.dumps(
            {"problem_name": env_args["problem_name"], "domain_name": "robosuite", "language_instruction": language}
        )
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["bddl_file_name"] = foreign_bddl
        data.attrs["bddl_file_content"] = bddl.read_text()
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["num_demos"] = 1
        data.attrs["total"] = len(states)
        demo = data.create_group("demo_0")
        demo.create_dataset("states", data=states)
        demo.create_dataset("actions", data=actions)
        demo.attrs["num_samples"] = len(states)
        demo.attrs["init_state"] = states[0]


def replay_command(*args: object):
    """`g3vla-cache replay-libero ARGS --quiet`, run in this process."""
    return CliRunner().invoke(main, ["replay-libero", *map(str, args), "--quiet"])


@pytest.fixture(scope="session")
def episode(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A short scripted episode: its simulator states, actions, and what its cameras saw."""
    env = simulator.make_env(SUITE, TASK_ID, SIZE)
    try:
        spec = episode_start.EpisodeSpec(SUITE, TASK_ID, init_index=0)
        obs = episode_start.start_episode(env, spec, seed=0)
        goal = scripted_policy.pick_place_goal(SUITE, TASK_ID)
        rows = []
        for step in scripted_rollout.scripted_episode(env, goal, obs, max_steps=STEPS):
            frames = simulator.camera_frames(env, step.obs)
            rows.append((step.sim_state, step.action, simulator.robot_state(step.obs), frames))
    finally:
        env.close()
    folder = tmp_path_factory.mktemp("libero_replay")
    states = np.stack([r[0] for r in rows])
    actions = np.stack([r[1] for r in rows])
    demo = folder / "demo.hdf5"
    write_demo_file(demo, simulator.bddl_path(SUITE, TASK_ID), "the BDDL's own wording", states, actions)
    root = folder / "replayed"
    result = replay_command(demo, "--out", root, "--size", SIZE)
    assert result.exit_code == 0, result.output
    return {
        "root": root,
        "stdout": result.stdout,
        "actions": actions,
        "robot_states": np.stack([r[2] for r in rows]),
        "frames": [r[3] for r in rows],
    }


@pytest.mark.slow
def test_replay_matches_the_recorded_episode(episode: dict) -> None:
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/replayed", root=episode["root"], video_backend="pyav", depth_output_unit="m")
    assert ds.meta.total_episodes == 1 and len(ds) == STEPS
    assert set(ds.meta.features) >= set(dataset_layout.dataset_features(SIZE))
    for i in range(0, STEPS, 6):
        item = ds[i]
        # A packaged task gets LIBERO's file-name instruction, as the LIBERO datasets write it.
        assert item["task"] == simulator.task_language(SUITE, TASK_ID)
        # robosuite samples a step's observation at its 24th of 25 physics substeps (and body poses
        # lag mj_step's integration by one more), while the stored state is the one at the step's
        # end; a replayed state is rendered from exactly that state. Recorded and replayed frames
        # therefore differ by about 4 ms of motion: up to a millimetre at the script's speeds.
        np.testing.assert_allclose(item["observation.state"].numpy(), episode["robot_states"][i], atol=3e-3)
        np.testing.assert_array_equal(item["action"].numpy(), episode["actions"][i].astype(np.float32))
        for camera, seen in episode["frames"][i].items():
            rgb = item[f"observation.images.{camera}"].numpy().transpose(1, 2, 0) * 255.0
            assert np.abs(rgb - seen.rgb).mean() < 6.0  # lossy video of the same render
            error = np.abs(item[f"observation.depth.{camera}"].numpy()[0] - seen.depth)
            assert np.median(error) < 2e-3 and (error > 0.01).mean() < 0.02  # large only at depth edges
            np.testing.assert_allclose(item[f"observation.calib.{camera}.extrinsics"].numpy().reshape(4, 4), seen.c2w, atol=3e-3)
            np.testing.assert_allclose(item[f"observation.calib.{camera}.intrinsics"].numpy().reshape(3, 3), seen.K)


@pytest.mark.slow
def test_command_prints_the_dataset_path_last(episode: dict) -> None:
    assert episode["stdout"].strip().splitlines()[-1] == str(episode["root"])


@pytest.mark.slow
def test_replayed_dataset_builds_without_a_profile(episode: dict) -> None:
    """It is in the recorder's layout, so `build --dataset DIR` needs no --profile."""
    _, profile = resolve_dataset(str(episode["root"]))
    assert {cam.name for cam in profile.cameras} == set(simulator.CAMERAS)
    assert all(cam.depth_key is not None for cam in profile.cameras)


def _short_demo(path: Path, states: int, actions: int) -> Path:
    zeros = np.zeros((states, 1)), np.zeros((actions, simulator.ACTION_DIM))
    write_demo_file(path, simulator.bddl_path(SUITE, TASK_ID), "a task", *zeros)
    return path


def _missing_file(tmp_path: Path) -> Path:
    return tmp_path / "absent.hdf5"


def _empty_folder(tmp_path: Path) -> Path:
    (tmp_path / "demos").mkdir()
    return tmp_path / "demos"


def _text_file(tmp_path: Path) -> Path:
    (tmp_path / "demo.hdf5").write_text("not an hdf5 file")
    return tmp_path / "demo.hdf5"


def _other_layout(tmp_path: Path) -> Path:
    with h5py.File(tmp_path / "other.hdf5", "w") as f:
        f.create_group("observations")
    return tmp_path / "other.hdf5"


def _no_demo_groups(tmp_path: Path) -> Path:
    with h5py.File(tmp_path / "empty.hdf5", "w") as f:
        f.create_group("data").create_group("mask")
    return tmp_path / "empty.hdf5"


BAD_INPUT = [
    pytest.param(_missing_file, "no demonstration file or folder at", id="missing file"),
    pytest.param(_empty_folder, "holds no .hdf5 demonstration file", id="empty folder"),
    pytest.param(_text_file, "is not an HDF5 file", id="not hdf5"),
    pytest.param(_other_layout, "has no 'data' group", id="other layout"),
    pytest.param(_no_demo_groups, "holds no demonstration", id="no demo groups"),
    pytest.param(lambda tmp_path: _short_demo(tmp_path / "demo.hdf5", 5, 4), "has 5 states but 4 actions", id="uneven demo"),
    pytest.param(lambda tmp_path: _short_demo(tmp_path / "demo.hdf5", 2, 2), "at least 3 frames", id="too short demo"),
]


@pytest.mark.parametrize(("make_input", "needle"), BAD_INPUT)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path: Path, make_input: Callable[[Path], Path], needle: str) -> None:
    result = replay_command(make_input(tmp_path), "--out", tmp_path / "out")
    assert_one_line_error(result.exit_code, result.stderr, needle)
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.partial").exists()


@pytest.mark.slow  # 54 s measured under load, though its input is refused
def test_existing_out_is_refused(tmp_path: Path) -> None:
    (tmp_path / "out").mkdir()
    result = replay_command(_short_demo(tmp_path / "demo.hdf5", 5, 5), "--out", tmp_path / "out")
    assert_one_line_error(result.exit_code, result.stderr, "exists")
    assert not any((tmp_path / "out").iterdir())


def test_packaged_task_found_from_a_foreign_path() -> None:
    name = "/data/x/bddl_files/libero_spatial/" + simulator.bddl_path("libero_spatial", 3).name
    assert simulator.packaged_task(name) == ("libero_spatial", 3)
    assert simulator.packaged_task("/data/x/bddl_files/my_suite/task.bddl") is None


def test_unpackaged_task_uses_the_stored_bddl(tmp_path: Path) -> None:
    content = simulator.bddl_path(SUITE, TASK_ID).read_text()
    attrs = {
        "bddl_file_name": "/elsewhere/custom/my_task.bddl",
        "bddl_file_content": content,
        "problem_info": json.dumps({"language_instruction": "put it there"}),
    }
    bddl, language = libero_replay.demo_task(attrs, tmp_path)
    assert bddl.read_text() == content and language == "put it there"
    with pytest.raises(DatasetError, match="no BDDL text"):
        libero_replay.demo_task({"bddl_file_name": "/elsewhere/custom/my_task.bddl"}, tmp_path)

"""The demonstration recorder at scale, in the real simulator: fresh placements never start from
a packaged init state (the ones evaluation uses), an episode's frames do not depend on how many
workers recorded it or on an interruption in between, and bad requests are refused up front."""

from __future__ import annotations

import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from support.cli import CLI, REPO, assert_one_line_error
from support.waits import exited, wait_until

pytest.importorskip("libero")
pytest.importorskip("lerobot")

from cache_schemas.errors import DatasetError
from libero_sim import episode_start, recorder, recording_parts, recording_plan, simulator
from pipeline.cli import main

pytestmark = pytest.mark.xdist_group("libero_demos")

TASKS = "libero_object:0,libero_object:1"
PER_TASK = 1
STEPS = 4


def _args(out: Path, workers: int) -> list[str]:
    return [
        "record-libero",
        "--out",
        str(out),
        "--tasks",
        TASKS,
        "--episodes-per-task",
        str(PER_TASK),
        "--max-steps",
        str(STEPS),
        "--keep",
        "all",
        "--workers",
        str(workers),
        "--quiet",
    ]


@pytest.fixture(scope="module")
def two_workers(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demos") / "two"
    result = CliRunner().invoke(main, _args(out, 2))
    assert result.exit_code == 0, result.stderr
    return out


@pytest.fixture(scope="module")
def one_worker_resumed(tmp_path_factory) -> tuple[Path, str]:
    """One worker, killed (SIGKILL) once its first episode is done, then run again."""
    out = tmp_path_factory.mktemp("demos") / "one"
    parts = out.with_name(out.name + ".parts")
    stdout, stderr = out.with_name("stdout"), out.with_name("stderr")
    with open(stdout, "w") as sink, open(stderr, "w") as errors:
        proc = subprocess.Popen([*CLI, *_args(out, 1)], cwd=REPO, stdout=sink, stderr=errors, start_new_session=True)
    wait_until(lambda: list(parts.glob("*-ep*.json")), "a first recorded episode", exited(proc))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # A command's stdout is its result (the dataset's path, which this run never reached), and its
    # stderr its own lines: what LIBERO and robosuite print as they load in this fresh process is dropped.
    assert stdout.read_text() == ""
    assert not [n for n in ("using task orders", "gym is installed", "private macro file") if n in stderr.read_text()]
    done_before = len(list(parts.glob("*-ep*.json")))
    assert 1 <= done_before < PER_TASK * 2 and not out.exists()
    result = CliRunner().invoke(main, _args(out, 1))
    assert result.exit_code == 0, result.stderr
    assert f"{done_before} were already there" in result.stderr
    return out, result.stderr


def _dataset(root: Path):
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset("g3vla/libero_sim", root=root, video_backend="pyav", depth_output_unit="m")


@pytest.mark.slow
def test_frames_do_not_depend_on_workers_or_an_interruption(two_workers: Path, one_worker_resumed: tuple[Path, str]) -> None:
    a, b = _dataset(two_workers), _dataset(one_worker_resumed[0])
    assert a.meta.total_episodes == b.meta.total_episodes == PER_TASK * 2 and len(a) == len(b) == PER_TASK * 2 * STEPS
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert x["task"] == y["task"] and int(x["episode_index"]) == int(y["episode_index"])
        for key, value in x.items():
            if hasattr(value, "numpy"):
                np.testing.assert_array_equal(value.numpy(), y[key].numpy(), err_msg=key)
    # episodes in the request's order: task by task
    tasks = [a[i]["task"] for i in range(0, len(a), STEPS)]
    assert tasks == [simulator.task_language("libero_object", t) for t in (0, 1)]
    record_a, record_b = recording_parts.recording_record(two_workers), recording_parts.recording_record(one_worker_resumed[0])
    assert [e["placement_seed"] for e in record_a["episodes"]] == [e["placement_seed"] for e in record_b["episodes"]]
    assert len({e["placement_seed"] for e in record_a["episodes"]}) == 2


def _distance_to_packaged(suite: str, task_id: int, objects: dict[str, list[float]]) -> float:
    """The smallest, over the task's packaged init states, of the largest object displacement."""
    env = simulator.make_model_env(suite, task_id)
    try:
        return min(
            max(float(np.linalg.norm(np.asarray(objects[b][:3]) - p)) for b, p in simulator.free_body_positions(env, state).items())
            for state in simulator.init_states(suite, task_id)
        )
    finally:
        env.close()


@pytest.mark.slow
def test_fresh_placements_never_start_from_a_packaged_init_state(two_workers: Path, libero_recording) -> None:
    """Object positions at reset against all 50 of the task's packaged init states. The session's
    benchmark-placement recording shows the comparison can fail: its episodes sit at distance 0."""
    for episode in recording_parts.recording_record(two_workers)["episodes"]:
        e = episode["episode"]
        assert e["init_index"] is None and episode["placement_seed"] is not None
        # libero_object's regions are small (the picked object is fixed, others move by millimetres
        # to 1.5 cm), so a fresh placement can be a few millimetres from a packaged one; the
        # recorder refuses one whose every object is within SAME_PLACEMENT_M of a packaged state's.
        assert _distance_to_packaged(e["suite"], e["task_id"], episode["objects_start"]) > episode_start.SAME_PLACEMENT_M
    benchmark = recording_parts.recording_record(libero_recording[0])["episodes"]
    assert {ep["episode"]["suite"] for ep in benchmark} == {"libero_object", "libero_spatial"}
    for episode in benchmark:
        e = episode["episode"]
        assert _distance_to_packaged(e["suite"], e["task_id"], episode["objects_start"]) < 1e-6


@pytest.mark.slow
def test_the_progress_summary_names_rate_and_success(one_worker_resumed: tuple[Path, str]) -> None:
    summary = one_worker_resumed[1].strip().splitlines()[-1]
    assert "episodes/min" in summary and "scripted success" in summary and "kept 2 of 2" in summary


def test_a_different_request_does_not_reuse_the_parts(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    request = recording_plan.Recording((recording_plan.Episode("libero_object", 0, 0, None),), max_steps=STEPS, keep="all")
    recording_parts.claim_parts(out.with_name("ds.parts"), request)
    other = recording_plan.Recording((recording_plan.Episode("libero_object", 0, 0, None),), max_steps=STEPS + 1, keep="all")
    with pytest.raises(DatasetError, match="other options"):
        recorder.record(out, other, progress=False)


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["--tasks", "libero_goal:0", "--episodes-per-task", "1"], ["libero_goal:0", "not one pick-and-place"]),
        (["--tasks", "libero_object:99", "--episodes-per-task", "1"], ["libero_object has tasks 0-9"]),
        (["--tasks", "object0"], ["expected SUITE:ID"]),
    ],  # counts of 0 are refused by the command line itself (tests/test_bad_input.py)
)
def test_bad_requests_are_one_line_errors(tmp_path: Path, libero_loaded: None, args: list[str], needles: list[str]) -> None:
    result = CliRunner().invoke(main, ["record-libero", "--out", str(tmp_path / "ds"), *args])
    assert_one_line_error(result.exit_code, result.stderr, *needles)
    assert not any(tmp_path.iterdir())

"""The shipped LIBERO calibration table is what the simulator says, and covers every task.

Regenerating all 130 tasks takes minutes (an env per task), so the test regenerates a few tasks of
different scenes through the command and compares those entries and the hand-eye constants with the
shipped file; the full table is made by `g3vla-cache libero-calibration` (no options).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from support.cli import run_cli

from cache_schemas.profiles import builtin_table_path, load_profile
from cache_schemas.task_calibration import PerTask, TaskCamera, normalise_instruction
from libero_sim import simulator
from libero_sim.calibration_tables import TABLE_NAME

# The tests of the simulator, processes or builds are marked slow (`make test-fast` leaves them out).

# Different scene classes: floor (libero_object), kitchen-style tabletop (libero_goal), study (libero_10).
REGENERATED = [("libero_object", 4), ("libero_goal", 7), ("libero_10", 5)]
SAME = 1e-9  # the simulator's rounding between runs and machines


def _shipped() -> dict:
    return json.loads(builtin_table_path(TABLE_NAME).read_text())


@pytest.mark.slow
def test_regenerated_entries_equal_the_shipped_table(tmp_path):
    out = tmp_path / "table.json"
    run_cli("libero-calibration", "--tasks", ",".join(f"{s}:{t}" for s, t in REGENERATED), "--out", out, "--quiet")
    fresh, shipped = json.loads(out.read_text()), _shipped()
    by_task = {(e["suite"], e["task_id"]): e for e in shipped["per_task"]["agentview"]["tasks"]}
    assert fresh["image_size"] == shipped["image_size"] == [256, 256]
    for entry in fresh["per_task"]["agentview"]["tasks"]:
        old = by_task[(entry["suite"], entry["task_id"])]
        assert entry["instructions"] == old["instructions"] and entry["scene"] == old["scene"]
        np.testing.assert_allclose(entry["K"], old["K"], rtol=0, atol=SAME)
        np.testing.assert_allclose(entry["c2w"], old["c2w"], rtol=0, atol=SAME)
    for key in ("K", "ee_from_camera", "hand_from_camera", "grip_site_in_hand"):
        np.testing.assert_allclose(fresh["hand_eye"]["wrist"][key], shipped["hand_eye"]["wrist"][key], rtol=0, atol=SAME)


@pytest.mark.slow
def test_table_holds_the_robot_model_facts():
    """From robosuite's sources (docs/design.md, "Facts the code relies on"): the grip site is 0.097 m
    along the hand's z; the wrist camera sits 0.05 m along the hand's x with fovy 75 degrees;
    agentview has fovy 45 degrees."""
    wrist = _shipped()["hand_eye"]["wrist"]
    np.testing.assert_allclose(wrist["grip_site_in_hand"], [0, 0, 0.097], atol=1e-9)
    np.testing.assert_allclose(np.asarray(wrist["hand_from_camera"])[:3, 3], [0.05, 0, 0], atol=1e-9)
    assert abs(wrist["K"][0][0] - 128 / np.tan(np.radians(37.5))) < 1e-6
    agent = _shipped()["per_task"]["agentview"]["tasks"][0]
    assert abs(agent["K"][0][0] - 128 / np.tan(np.radians(22.5))) < 1e-6


@pytest.mark.slow
def test_table_covers_every_task_and_the_profiles_suites_resolve_uniquely():
    tasks = _shipped()["per_task"]["agentview"]["tasks"]
    assert sorted((e["suite"], e["task_id"]) for e in tasks) == sorted(
        (s, t) for s in simulator.PACKAGED_SUITES for t in range(simulator.num_tasks(s))
    )
    per_task = next(c for c in load_profile("libero_hub").cameras if c.name == "agentview").per_task
    for entry in tasks:
        if entry["suite"] in per_task.suites:
            for instruction in entry["instructions"]:
                _, c2w = per_task.lookup(instruction, 256, 256)
                np.testing.assert_allclose(c2w, entry["c2w"], rtol=0, atol=SAME)
    in_suites = [normalise_instruction(e["instructions"][0]) for e in tasks if e["suite"] in per_task.suites]
    assert len(in_suites) == len(set(in_suites)) == 40


def test_an_instruction_finds_its_task_with_and_without_a_final_full_stop():
    """The public LIBERO datasets and LIBERO's task names differ by a final full stop: either way
    round, the lookup finds that task's camera, not an error and not another task's."""
    K = ((309.0, 0.0, 128.0), (0.0, 309.0, 128.0), (0.0, 0.0, 1.0))

    def at(x: float) -> tuple:
        c2w = np.eye(4)
        c2w[0, 3] = x
        return tuple(map(tuple, c2w))

    entries = (
        TaskCamera("suite_a", 0, ("put the bowl on the plate",), K, at(1.0)),
        TaskCamera("suite_a", 1, ("put the bowl on the stove.",), K, at(2.0)),
    )
    table = PerTask(entries=entries, image_size=(256, 256), table="two tasks")
    assert table.lookup("put the bowl on the plate.", 256, 256)[1][0, 3] == 1.0
    assert table.lookup("put the bowl on the stove", 256, 256)[1][0, 3] == 2.0


def test_an_instruction_two_suites_share_under_one_camera_is_not_ambiguous():
    """Ambiguity is refused only between different cameras: the same camera in two suites, up to the
    simulator's rounding, is that camera (the different-camera case: test_libero_profiles.py)."""
    K = ((309.0, 0.0, 128.0), (0.0, 309.0, 128.0), (0.0, 0.0, 1.0))
    c2w = np.diag([1.0, -1.0, -1.0, 1.0])
    c2w[:3, 3] = [0.6, 0.0, 1.4]
    rounded = c2w.copy()
    rounded[0, 3] += 1e-12
    entries = tuple(
        TaskCamera(suite, 3, ("put the bowl on the plate",), K, tuple(map(tuple, pose)))
        for suite, pose in (("suite_a", c2w), ("suite_b", rounded))
    )
    _, found = PerTask(entries=entries, image_size=(256, 256), table="two suites").lookup("put the bowl on the plate", 256, 256)
    np.testing.assert_allclose(found, c2w, rtol=0, atol=1e-9)

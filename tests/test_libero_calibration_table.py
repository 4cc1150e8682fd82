"""The shipped LIBERO calibration table is what the simulator says, and covers every task.

Regenerating all 130 tasks takes minutes (an env per task), so the test regenerates a few tasks of
different scenes through the command and compares those entries and the hand-eye constants with the
shipped file; the full table is made by `g3vla-cache libero-calibration` (no options).
"""

from __future__ import annotations

import json

import numpy as np
from conftest import run_cli

from cache_schemas.profiles import builtin_table_path, load_profile
from cache_schemas.task_calibration import normalise_instruction
from libero_sim import simulator
from libero_sim.calibration_tables import TABLE_NAME
import pytest

pytestmark = pytest.mark.slow  # the simulator, processes or builds: `make test-fast` leaves it out

# Different scene classes: floor (libero_object), kitchen-style tabletop (libero_goal), study (libero_10).
REGENERATED = [("libero_object", 4), ("libero_goal", 7), ("libero_10", 5)]
SAME = 1e-9  # the simulator's rounding between runs and machines


def _shipped() -> dict:
    return json.loads(builtin_table_path(TABLE_NAME).read_text())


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

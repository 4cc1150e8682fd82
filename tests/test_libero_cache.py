"""End to end on real LIBERO data: episodes recorded in the simulator, built into a cache, reopened,
audited; and the camera contract checked on the simulator's own depth and calibration."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from support.camera_mutations import MUTATIONS

import cache_schemas.frames as frames_module
from cache_schemas.camera import ImageTransform, transform_image
from cache_schemas.format import open_cache
from cache_schemas.gate import gate_mask
from diagnostics.consistency import cross_view_agreement
from pipeline.cli import main
from pipeline.datasets import resolve_dataset
from pipeline.sources.lerobot_source import LeRobotSource
from teacher.base import TeacherBatch
from teacher.sim_depth import SimDepthTeacher


def test_cache_rows_align_with_the_dataset(libero_dataset, libero_cache):
    from lerobot.datasets import LeRobotDataset

    cache = open_cache(libero_cache)
    ds = LeRobotDataset("local/dataset", root=libero_dataset, download_videos=False).hf_dataset.with_format("numpy")
    assert cache.num_frames == len(ds) > 0
    np.testing.assert_array_equal(cache.array("episode_index")[:], ds["episode_index"][:])
    np.testing.assert_array_equal(cache.array("frame_index")[:], ds["frame_index"][:])
    assert set(np.unique(ds["episode_index"][:])) == {0, 1}
    assert cache.cameras == ["agentview", "wrist"]


def test_audit_reports_what_the_cache_holds(libero_cache):
    result = CliRunner().invoke(main, ["audit", str(libero_cache), "--json"])
    assert result.exit_code == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["complete"] and report["teacher"]["name"] == "sim_depth" and not report["random_init_teacher"]
    agent = report["per_camera"]["agentview"]
    # Agentview depth 0.68-3.1 m, fovy 45 deg -> f = 309.02 at 256 px, 270.39 at 224
    # (docs/design.md, "Facts the code relies on").
    assert 0.6 < agent["depth_m_percentiles"]["p50"] < 3.2
    assert agent["K"]["fx"]["min"] == pytest.approx(0.5 * 224 / np.tan(np.radians(22.5)), rel=1e-4)
    assert agent["K"]["cx"]["min"] == pytest.approx(112.0)
    assert agent["gate_pass_rate"] > 0.9
    assert report["per_camera"]["wrist"]["pose"]["det_R"] == [1]


def _frames_agreement(cache_path, rows) -> list:
    cache = open_cache(cache_path)
    tau = cache.attrs["gate_tau"]
    results = []
    for r in rows:
        t = cache.array("targets")[r].astype(np.float32)
        K, c2w = cache.array("K")[r], cache.array("c2w")[r]
        gate = gate_mask(t[:, 3], tau)
        results.append(cross_view_agreement(t[1], gate[1], c2w[1], t[0], gate[0], K[0], c2w[0]))  # wrist -> agentview
    return results


def test_wrist_depth_agrees_with_agentview_depth(libero_cache):
    cache = open_cache(libero_cache)
    results = _frames_agreement(libero_cache, range(0, cache.num_frames, 4))
    print("wrist -> agentview:", [(a.points, round(a.agree, 3), round(a.nearer, 4)) for a in results])
    assert all(a.points > 1000 for a in results)
    assert np.mean([a.consistent for a in results]) >= 0.9


@pytest.fixture(scope="module")
def sim_frames(libero_dataset):
    root, profile = resolve_dataset(str(libero_dataset))
    return LeRobotSource(root, profile).read(0, 6, with_depth=True)


def _stored_agreements(batch, stored: ImageTransform) -> list:
    """Wrist -> agentview agreement of each frame, with the recorded frames stored under `stored`
    (as the Hub's LIBERO copies store theirs rotated) and converted by the pipeline's function."""
    teacher = SimDepthTeacher()
    results = []
    for i in range(len(batch.index)):
        views = {}
        for cam in ("agentview", "wrist"):
            f = batch.cameras[cam]
            view = frames_module.convert_view(
                transform_image(f.rgb[i], stored), transform_image(f.depth[i], stored), f.K[i], f.c2w[i], stored
            )
            views[cam] = (
                teacher.predict(TeacherBatch(view.rgb[None, None], view.K[None, None], view.depth[None, None], np.ones((1, 1), bool)))[
                    0, 0
                ],
                view,
            )
        (ta, va), (tw, vw) = views["agentview"], views["wrist"]
        results.append(cross_view_agreement(tw, tw[3] > 0, vw.c2w, ta, ta[3] > 0, va.K, va.c2w))
    return results


@pytest.mark.parametrize("stored", list(ImageTransform))
def test_sim_agreement_holds_under_every_storage(stored, sim_frames):
    results = _stored_agreements(sim_frames, stored)
    assert np.mean([a.consistent for a in results]) >= 0.8, results


# robosuite's cameras are centred (cx = W / 2), so W - cx = cx: a missing cx/cy update on a flip is
# invisible on LIBERO data. Those two are caught on the analytic scene's off-centre cameras.
SIM_MUTATIONS = [name for name in MUTATIONS if "cx update" not in name and "cy update" not in name]


@pytest.mark.parametrize("name", SIM_MUTATIONS)
def test_sim_agreement_fails_when_one_update_is_left_out(name, sim_frames, monkeypatch):
    attr, broken, stored = MUTATIONS[name]
    monkeypatch.setattr(frames_module, attr, broken)
    results = _stored_agreements(sim_frames, stored)
    assert not any(a.consistent for a in results), f"{name}: agreement survived the mutation: {results}"

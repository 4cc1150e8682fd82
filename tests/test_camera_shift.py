"""Camera viewpoint shift (libero_sim/camera_shift.py): the drawn pose's geometry, seeding, bad
bands, and in the real simulator: the moved camera renders where its recorded K and camera-to-world
say, `none` is today's observation byte for byte, and a randomized recording's cameras agree with
each other under the audit's cross-view check."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner
from support.builds import build_cache
from support.cli import assert_one_line_error

from cache_schemas.errors import G3VLAError
from libero_sim.camera_shift import (
    LEVELS,
    CameraChange,
    CameraMove,
    CameraPose,
    draw,
    look_at,
    moved,
    nominal_pose,
    resolve_shift,
    surface_point,
)

NOMINAL = CameraPose(np.array([0.9, 0.0, 0.65]), look_at(np.array([0.9, 0.0, 0.65]), np.array([-0.1, 0.0, 0.0])), 45.0)


def test_no_change_is_the_nominal_camera_even_with_a_roll() -> None:
    c, s = math.cos(0.1), math.sin(0.1)
    rolled = CameraPose(NOMINAL.position, NOMINAL.rotation @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), 45.0)
    for nominal in (NOMINAL, rolled):
        same = moved(nominal, 0.0, CameraChange())
        np.testing.assert_allclose(same.position, nominal.position, atol=1e-12)
        np.testing.assert_allclose(same.rotation, nominal.rotation, atol=1e-12)


def test_an_orbit_keeps_the_look_at_point_in_the_image_centre() -> None:
    """Azimuth and elevation move the camera on a sphere about the look-at point, which stays on
    the optical axis; distance scales the radius; roll turns the image about the axis; fovy adds."""
    target = surface_point(NOMINAL, 0.0)
    radius = np.linalg.norm(NOMINAL.position - target)
    pose = moved(NOMINAL, 0.0, CameraChange(azimuth_deg=30, elevation_deg=-10, distance_fraction=0.2, roll_deg=5, fovy_deg=-4))
    np.testing.assert_allclose(np.linalg.norm(pose.position - target), 1.2 * radius, rtol=1e-12)
    axis = -pose.rotation[:, 2]
    np.testing.assert_allclose(axis, (target - pose.position) / np.linalg.norm(target - pose.position), atol=1e-12)
    nominal_elevation = math.degrees(math.asin((NOMINAL.position - target)[2] / radius))
    assert math.degrees(math.asin((pose.position - target)[2] / (1.2 * radius))) == pytest.approx(nominal_elevation - 10)
    offset = pose.position - target
    assert math.degrees(math.atan2(offset[1], offset[0])) == pytest.approx(30.0)
    assert np.linalg.det(pose.rotation) == pytest.approx(1.0)
    # roll: the camera's x axis turned by 5 degrees from the no-roll camera's, towards its y axis
    unrolled = look_at(pose.position, target)
    x = pose.rotation[:, 0]
    assert math.degrees(math.atan2(x @ unrolled[:, 1], x @ unrolled[:, 0])) == pytest.approx(5.0)
    assert pose.fovy_deg == 41.0
    shifted = moved(NOMINAL, 0.0, CameraChange(lookat_offset_m=0.1, lookat_direction_deg=90))
    np.testing.assert_allclose(shifted.position - NOMINAL.position, [0, 0.1, 0], atol=1e-12)


def test_one_trial_draws_one_camera_and_another_trial_another() -> None:
    a, b = draw(7, "libero_object", 0, 3), draw(7, "libero_object", 0, 3)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, draw(7, "libero_object", 0, 4))
    assert not np.allclose(a, draw(8, "libero_object", 0, 3))
    small, large = LEVELS["small"].change(a), LEVELS["large"].change(a)
    assert np.sign(small.azimuth_deg) == np.sign(large.azimuth_deg) and abs(small.azimuth_deg) < abs(large.azimuth_deg) <= 50
    assert LEVELS["none"].change(a) == CameraChange(lookat_direction_deg=LEVELS["none"].change(a).lookat_direction_deg)


def test_a_band_is_a_size_range_so_a_held_out_level_lies_outside_the_training_one(tmp_path) -> None:
    spec = tmp_path / "outside.json"
    spec.write_text(json.dumps({"azimuth_deg": [30, 40]}))
    shift = resolve_shift(str(spec), "--camera-shift")
    assert shift.name == "outside"
    assert all(30 <= abs(shift.shift.change(draw(0, k)).azimuth_deg) <= 40 for k in range(50))


@pytest.mark.parametrize(
    ("bands", "needles"),
    [
        ("sideways", ["'sideways'", "none, small, medium, large"]),
        ({"azimuth": [0, 5]}, ["unknown key 'azimuth'", "azimuth_deg"]),
        ({"roll_deg": [5, 1]}, ["roll_deg", "0 <= min <= max"]),
        ({"distance_fraction": [0, 1.5]}, ["distance_fraction", "look-at point"]),
        ({"fovy_deg": [0, 200]}, ["fovy_deg", "(0, 180)"]),
        ({"azimuth_deg": [0, 1e300]}, ["azimuth_deg", "at most 180 degrees"]),
        ({"roll_deg": [0, 181]}, ["roll_deg", "at most 180 degrees"]),
        ({"elevation_deg": [0, "10"]}, ["elevation_deg[1]", "valid number"]),
    ],
    ids=[
        "unknown-level",
        "unknown-key",
        "band-reversed",
        "distance-through",
        "fovy-outside",
        "azimuth-huge",
        "roll-over-half-turn",
        "string-number",
    ],
)
def test_bad_bands_are_one_line(tmp_path, bands, needles) -> None:
    if isinstance(bands, dict):
        (tmp_path / "bad.json").write_text(json.dumps(bands))
        bands = str(tmp_path / "bad.json")
    with pytest.raises(G3VLAError) as error:
        resolve_shift(bands, "--camera-shift")
    assert "\n" not in str(error.value)
    for needle in needles:
        assert needle in str(error.value), str(error.value)


# --- in the simulator ---------------------------------------------------------------------------

SUITE, TASK, RENDER = "libero_object", 0, 256


@pytest.fixture(scope="module")
def env():
    pytest.importorskip("libero")
    from libero_sim import simulator

    env = simulator.make_env(SUITE, TASK, RENDER)
    yield env
    env.close()


def start(env, level: str | None, trial: int = 3):
    from libero_sim import simulator
    from libero_sim.episode_start import EpisodeSpec, start_episode

    camera = None if level is None else CameraMove(LEVELS[level], draw(7, SUITE, TASK, trial))
    obs = start_episode(env, EpisodeSpec(SUITE, TASK, 0), 7, camera)
    return simulator.camera_frames(env, obs)["agentview"]


@pytest.mark.slow
def test_the_moved_camera_renders_where_its_recorded_calibration_says(env) -> None:
    """Object meshes projected with the moved camera's recorded K and c2w fall on the objects'
    rendered silhouettes within 2 px; with the nominal camera's, every one misses by over 3 times that."""
    from support.sim_masks import isolated_silhouette, mesh_objects, pixel_box

    from cache_schemas.camera import project
    from libero_sim import simulator

    nominal = start(env, "none")
    frame = start(env, "large")
    assert not np.allclose(frame.c2w, nominal.c2w, atol=1e-3) and frame.K[0, 0] != nominal.K[0, 0]
    errors, nominal_errors = {}, {}
    for name in mesh_objects(env):
        silhouette = isolated_silhouette(env, "agentview", name, RENDER)
        vertices = simulator.object_vertices(env, name)
        uv, z = project(frame.K, frame.c2w, vertices)
        box = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
        if np.all(z > 0.05) and box.min() > 1 and box.max() < RENDER - 1 and silhouette.sum() >= 16:
            errors[name] = float(np.abs(box - pixel_box(silhouette)).max())
            uv0, _ = project(nominal.K, nominal.c2w, vertices)
            nominal_errors[name] = float(np.abs(np.r_[uv0.min(0), uv0.max(0)] - pixel_box(silhouette)).max())
    assert len(errors) >= 3, errors
    assert max(errors.values()) <= 2.0, errors
    assert min(nominal_errors.values()) > 3 * 2.0, nominal_errors


@pytest.mark.slow
def test_none_is_todays_observation_byte_for_byte_and_large_is_not(env) -> None:
    today, none, large = start(env, None), start(env, "none"), start(env, "large")
    np.testing.assert_array_equal(none.rgb, today.rgb)
    np.testing.assert_array_equal(none.depth, today.depth)
    np.testing.assert_array_equal(none.K, today.K)
    np.testing.assert_array_equal(none.c2w, today.c2w)
    assert np.abs(large.rgb.astype(int) - today.rgb.astype(int)).mean() > 10


@pytest.mark.slow
def test_a_shift_that_puts_the_camera_under_the_table_is_refused_before_recording(tmp_path, libero_loaded) -> None:
    from pipeline.cli import main

    spec = tmp_path / "low.json"
    spec.write_text(json.dumps({"elevation_deg": [0, 40]}))  # libero_object's camera looks down at 32 degrees
    out = tmp_path / "data"
    result = CliRunner().invoke(
        main,
        ["record-libero", "--out", str(out), "--tasks", "libero_object:0", "--episodes-per-task", "1", "--camera-randomization", str(spec)],
    )
    assert_one_line_error(result.exit_code, result.stderr, "low on libero_object:0", "under the table")
    assert not out.exists() and not (tmp_path / "data.parts").exists()


@pytest.mark.slow
def test_a_randomized_recording_passes_the_cross_view_audit(tmp_path) -> None:
    """Two fresh episodes with the camera moved (`large`): each episode's recorded agentview
    extrinsics are the moved camera's (one per episode, not the nominal), and the audit finds the
    wrist and agentview depths agreeing, which a wrong K or c2w of the moved camera would break."""
    from cache_schemas.format import open_cache
    from cache_schemas.gate import gate_mask
    from diagnostics.audit import audit_cache
    from diagnostics.consistency import cross_view_agreement
    from libero_sim.recorder import record_libero
    from libero_sim.recording_parts import recording_record

    root = record_libero(
        tmp_path / "data",
        tasks=[(SUITE, TASK)],
        episodes_per_task=2,
        max_steps=12,
        size=128,
        keep="all",
        progress=False,
        camera=resolve_shift("large", "--camera-randomization"),
    )
    episodes = recording_record(root)["episodes"]
    cameras = [np.array(e["camera"]["c2w"]).reshape(4, 4) for e in episodes]
    assert not np.allclose(cameras[0], cameras[1], atol=1e-3)
    out = tmp_path / "cache"
    build_cache(root, out, shard_size=8)
    cache = open_cache(out)
    c2w, episode = cache.array("c2w")[:], cache.array("episode_index")[:]
    for k, expected in enumerate(cameras):
        np.testing.assert_allclose(c2w[episode == k, 0], np.broadcast_to(expected, c2w[episode == k, 0].shape), atol=1e-5)
    report = audit_cache(cache)
    pair = report["cross_view"]["wrist->agentview"]
    assert pair["consistent_frames"] >= 0.9, pair
    # The check has teeth: the nominal camera's K and c2w in place of the moved one's break it.
    nominal = start_nominal_calibration(cache.array("K")[0, 0].copy())
    targets, K = cache.array("targets")[:].astype(np.float32), cache.array("K")[:]
    gate = gate_mask(targets[:, :, 3], cache.attrs["gate_tau"])
    wrong = [
        cross_view_agreement(targets[r, 1], gate[r, 1], c2w[r, 1], targets[r, 0], gate[r, 0], nominal[0], nominal[1]).consistent
        for r in range(len(targets))
    ]
    right = [
        cross_view_agreement(targets[r, 1], gate[r, 1], c2w[r, 1], targets[r, 0], gate[r, 0], K[r, 0], c2w[r, 0]).consistent
        for r in range(len(targets))
    ]
    assert np.mean(right) >= 0.9 and np.mean(wrong) <= 0.1, (np.mean(right), np.mean(wrong))


def start_nominal_calibration(K_moved: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The unmoved agentview camera's (K at the cache's size, c2w) in libero_object's scene."""
    from libero_sim import simulator

    env = simulator.make_model_env(SUITE, TASK)
    try:
        nominal = nominal_pose(env)
    finally:
        env.close()
    K = K_moved.copy()
    K[0, 0] = K[1, 1] = 0.5 * 2 * K[0, 2] / math.tan(math.radians(nominal.fovy_deg) / 2)
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = nominal.rotation @ np.diag([1.0, -1.0, -1.0]), nominal.position  # MuJoCo camera axes -> OpenCV
    return K, c2w


@pytest.mark.slow
@pytest.mark.parametrize(
    ("shift", "needles"),
    [
        ("none,sideways", ["--camera-shift 'sideways'", "not a level"]),
        ("large,large", ["names a camera shift twice"]),
        ("low.json", ["low on libero_object:0", "under the table"]),
    ],
    ids=["unknown-level", "twice", "under-the-table"],
)
def test_bad_camera_shifts_stop_an_evaluation_before_it_asks_a_server(tmp_path, monkeypatch, libero_loaded, shift, needles) -> None:
    from evaluation.cli import main

    (tmp_path / "low.json").write_text(json.dumps({"elevation_deg": [0, 40]}))
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "eval"
    # No server listens on the port: reaching it would be a different error.
    result = CliRunner().invoke(
        main,
        [
            "libero",
            "--server",
            "ws://127.0.0.1:9",
            "--suites",
            "libero_object",
            "--tasks",
            "0",
            "--trials-per-task",
            "1",
            "--camera-shift",
            shift,
            "--out",
            str(out),
            "--quiet",
        ],
    )
    assert_one_line_error(result.exit_code, result.stderr, *needles)
    assert not out.exists()

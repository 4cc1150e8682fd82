"""Where objects start (libero_sim/placements.py): bad choices and rings are one line; evaluation
placements are their own seed stream; and in the real simulator, wide placements and rings drawn by
LIBERO's own samplers lie in their bounds, apart, on the surface, the same for the same seed whatever
reset came before, never where a recording's start, and a trial's record carries them."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from support.cli import REPO, assert_one_line_error
from support.experiment import assert_new_from, evaluation_change, planned_keys, record_change

from cache_schemas.errors import G3VLAError
from libero_sim.placements import (
    DEFAULT_RADIUS_M,
    FLAT_BOX_YAW_DEG,
    FLAT_BOXES,
    NamedPlacement,
    PlacementBands,
    Ring,
    check_on_tasks,
    resolve,
    trial_seed,
)


@pytest.mark.parametrize(
    ("text", "radius", "rings", "needles"),
    [
        ("wide", -0.01, None, ["--placement-radius -0.01", "a half-width in metres, 0 to"]),
        ("wide", math.nan, None, ["--placement-radius nan"]),
        ("wide", 1e9, None, ["--placement-radius 1000000000.0", "0 to 0.4"]),
        ("fresh", 0.05, None, ["--placement-radius", "wide only", "'fresh'"]),
        ("sideways", None, None, ["'sideways'", "fresh, benchmark, wide"]),
        ("ring.json", None, {"default": {"min_m": 0.07, "max_m": 0.04}}, ["default", "min_m < max_m", "min_m 0.07"]),
        ("ring.json", None, {"objects": {"basket": {"min_m": 0.05, "max_m": 0.02}}}, ["objects.basket", "min_m < max_m"]),
        ("ring.json", None, {"default": {"min_m": 0.05, "max_m": 0.05}}, ["default", "or both 0"]),
        ("ring.json", None, {"default": {"max": 0.04}}, ["unknown key 'max'", "min_m, max_m, yaw_deg"]),
        ("ring.json", None, {"default": {"max_m": -0.04}}, ["default.max_m", "greater than or equal to 0"]),
        ("ring.json", None, {"objects": {"basket": {"max_m": 2.0}}}, ["objects.basket.max_m", "less than or equal to 0.4"]),
        ("ring.json", None, {"default": {"yaw_deg": 270}}, ["default.yaw_deg", "less than or equal to 180"]),
        ("ring.json", None, "{not json", ["ring.json is not valid JSON"]),
        ("wide.json", None, {}, ["its name 'wide' is a placement choice's"]),
    ],
    ids=[
        "negative-radius",
        "nan-radius",
        "radius-past-the-table",
        "radius-without-wide",
        "unknown-choice",
        "ring-reversed",
        "object-ring-reversed",
        "ring-of-no-width",
        "unknown-key",
        "negative-ring",
        "ring-past-the-table",
        "yaw-over-half-turn",
        "malformed-file",
        "file-named-like-a-choice",
    ],
)
def test_bad_placements_are_one_line(tmp_path: Path, text: str, radius: float | None, rings, needles: list[str]) -> None:
    if rings is not None:
        (tmp_path / text).write_text(rings if isinstance(rings, str) else json.dumps(rings))
        text = str(tmp_path / text)
    with pytest.raises(G3VLAError) as error:
        resolve(text, radius, "--placements")
    assert "\n" not in str(error.value)
    for needle in needles:
        assert needle in str(error.value), str(error.value)


def test_a_ring_file_is_read_as_written(tmp_path: Path) -> None:
    path = tmp_path / "heldout.json"
    path.write_text(json.dumps({"default": {"min_m": 0.04, "max_m": 0.07}, "objects": {"basket_1": {"max_m": 0.02, "yaw_deg": 0}}}))
    named = resolve(str(path), None, "--placements")
    assert named.name == "heldout"
    assert named.bands.ring("alphabet_soup_1", "alphabet_soup") == Ring(0.04, 0.07, 180.0)
    assert named.bands.ring("basket_1", "basket") == Ring(0.0, 0.02, 0.0)
    assert NamedPlacement.from_dict(json.loads(json.dumps(named.as_dict()))) == named
    wide = resolve("wide", 0.05, "--placements")
    assert wide.bands.default == Ring(0.0, 0.05) and wide.bands.ring("cream_cheese_1", "cream_cheese").yaw_deg == FLAT_BOX_YAW_DEG
    assert resolve("wide", None, "--placements").bands.default.max_m == DEFAULT_RADIUS_M
    assert resolve("fresh", None, "--placements") == NamedPlacement("fresh")


def test_evaluation_placements_never_use_a_recordings_seed() -> None:
    """Trial k's env seed is a function of (evaluation seed, suite, task, trial) in its own stream:
    fixed across runs and machines (SeedSequence is platform-independent), and none of a grid of
    recordings' placement seeds (recording seed, task, slot, attempt)."""
    from libero_sim.recording_plan import Episode, placement_seed

    assert trial_seed(7, "libero_object", 0, 0) == trial_seed(7, "libero_object", 0, 0) == 3468383720
    evaluation = {trial_seed(s, "libero_object", t, k) for s in range(8) for t in range(3) for k in range(20)}
    recording = {
        placement_seed(s, Episode("libero_object", t, k, None), a) for s in range(8) for t in range(3) for k in range(20) for a in range(10)
    }
    assert len(evaluation) == 8 * 3 * 20 and not evaluation & recording


def test_a_file_naming_an_object_no_task_has_is_refused(tmp_path: Path) -> None:
    pytest.importorskip("libero")
    named = NamedPlacement("rings", PlacementBands(objects={"teapot": Ring(), "basket": Ring()}))
    with pytest.raises(
        G3VLAError, match=r"--placements rings: teapot names no LIBERO object class nor an object of libero_object:0 \(theirs: .*basket_1"
    ):
        check_on_tasks(named, [("libero_object", 0)], "--placements")
    # an object of the task by name or class, or any class of LIBERO's (libero_object:0 has no ketchup)
    check_on_tasks(
        NamedPlacement("rings", PlacementBands(objects={"basket_1": Ring(), "alphabet_soup": Ring(), "ketchup": Ring()})),
        [("libero_object", 0)],
        "--placements",
    )
    with pytest.raises(G3VLAError, match="ketchup_1 names no LIBERO object class"):
        check_on_tasks(NamedPlacement("rings", PlacementBands(objects={"ketchup_1": Ring()})), [("libero_object", 0)], "--placements")
    heldout = resolve(str(REPO / "experiments/placements_heldout.json"), None, "--placements")  # the README's held-out ring
    check_on_tasks(heldout, [("libero_object", t) for t in range(3)], "--placements")
    assert heldout.bands.ring("milk_1", "milk") == Ring(0.04, 0.07) and heldout.bands.ring("butter_1", "butter").yaw_deg == FLAT_BOX_YAW_DEG


def test_the_commands_refuse_bad_placements_in_one_line(tmp_path: Path, libero_loaded) -> None:
    from evaluation.cli import main as eval_main
    from pipeline.cli import main as cache_main

    runner = CliRunner()
    result = runner.invoke(cache_main, ["record-libero", "--out", str(tmp_path / "ds"), "--placements", "wide", "--placement-radius", "-1"])
    assert_one_line_error(result.exit_code, result.stderr, "--placement-radius -1.0")
    rings = tmp_path / "rings.json"
    rings.write_text(json.dumps({"objects": {"teapot": {"max_m": 0.02}}}))
    result = runner.invoke(
        eval_main,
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
            "--placements",
            str(rings),
            "--out",
            str(tmp_path / "eval"),
            "--quiet",
        ],
    )
    assert_one_line_error(result.exit_code, result.stderr, "teapot names no LIBERO object class")
    assert not (tmp_path / "ds").exists() and not (tmp_path / "eval").exists()


HELD_OUT = {"default": {"min_m": 0.04, "max_m": 0.07}}


@pytest.mark.parametrize(
    ("first", "before", "after"),
    [
        ("record", None, record_change(placements="wide")),
        ("record", record_change(placements="wide"), record_change(placements="wide", placement_radius=0.04)),
        ("eval", None, evaluation_change(placements="wide")),
        ("eval", evaluation_change(placements="wide"), evaluation_change(placements="wide", placement_radius=0.04)),
        ("eval", evaluation_change(placements="wide"), evaluation_change(placements="heldout.json")),
    ],
    ids=["wide-recording", "recording-radius", "wide-evaluation", "evaluation-radius", "held-out-ring"],
)
def test_a_changed_placement_makes_new_steps(tmp_path: Path, libero_loaded, first: str, before, after) -> None:
    """A recording's or an evaluation's placements (choice, radius, rings) are inputs of its step:
    changing one makes that step and every step after it new, and none before."""
    (tmp_path / "heldout.json").write_text(json.dumps(HELD_OUT))
    assert_new_from(first, planned_keys(tmp_path, *[b for b in (before,) if b]), planned_keys(tmp_path, *[b for b in (before, after) if b]))


def test_placements_as_written_before_keep_their_steps(tmp_path: Path, libero_loaded) -> None:
    """A spec that names the defaults (fresh recordings, benchmark evaluations) plans the steps it
    planned before placements were an input."""
    assert planned_keys(tmp_path) == planned_keys(tmp_path, record_change(placements="fresh"), evaluation_change(placements="benchmark"))


def test_a_spec_with_a_bad_placement_is_refused_before_any_step(tmp_path: Path, libero_loaded) -> None:
    with pytest.raises(G3VLAError, match="data.record.placement_radius applies to data.record.placements wide only"):
        planned_keys(tmp_path, record_change(placement_radius=0.05))
    with pytest.raises(G3VLAError, match="evaluation.placement_radius -0.1: a half-width"):
        planned_keys(tmp_path, evaluation_change(placements="wide", placement_radius=-0.1))


# --- in the simulator ---------------------------------------------------------------------------

SUITE, TASK = "libero_object", 0  # alphabet soup into the basket, among five distractors (two flat boxes)
SEEDS = range(101, 107)
RING = Ring(0.04, 0.07)


@pytest.fixture(scope="module")
def env():
    """The env the recorder and the evaluation place objects in (soft resets), with tiny images."""
    pytest.importorskip("libero")
    from libero_sim import simulator

    env = simulator.make_env(SUITE, TASK, size=32, depth=False, hard_reset=False)
    yield env
    env.close()


def place(env, seed: int, bands: PlacementBands | None) -> dict[str, list[float]]:
    """The objects where the recorder's seeded reset puts them, under `bands` (None: LIBERO's own regions)."""
    from libero_sim import simulator
    from libero_sim.episode_start import place_fresh
    from libero_sim.placements import objects_start, widened

    with simulator.rendering(env, on=False), widened(env, bands):
        place_fresh(env, seed)
    return objects_start(env)


def region_centres(env) -> dict[str, np.ndarray]:
    """Body -> the xy centre of its BDDL region, as LIBERO's samplers hold it."""
    centres = {}
    for sampler in env.env.placement_initializer.samplers.values():
        (x_lo, x_hi), (y_lo, y_hi) = sampler.x_ranges[0], sampler.y_ranges[0]
        for obj in sampler.mujoco_objects:
            centres[obj.root_body] = np.array([(x_lo + x_hi) / 2, (y_lo + y_hi) / 2]) + np.asarray(sampler.reference_pos[:2])
    return centres


def offsets(env, start: dict[str, list[float]]) -> dict[str, float]:
    """Body -> the Chebyshev distance of its start from its region's centre."""
    return {body: float(np.abs(np.asarray(start[body][:2]) - centre).max()) for body, centre in region_centres(env).items()}


def turned(a: float, b: float) -> float:
    """|a - b| in degrees, the short way round."""
    return abs(math.degrees(math.remainder(a - b, 2 * math.pi)))


@pytest.fixture(scope="module")
def draws(env) -> dict:
    from libero_sim.placements import wide

    return {
        "default": place(env, SEEDS[0], None),
        "wide": [place(env, s, wide()) for s in SEEDS],
        "ring": [place(env, s, PlacementBands(default=RING)) for s in SEEDS],
    }


@pytest.mark.slow
def test_wide_placements_fill_their_squares_with_a_random_yaw(env, draws) -> None:
    """Every movable object within DEFAULT_RADIUS_M (Chebyshev) of its region's centre, some far from
    it (LIBERO's own reset puts each within 1.5 cm, most at the centre); yaw spread over the circle,
    but a flat box's within FLAT_BOX_YAW_DEG of LIBERO's orientation."""
    default = offsets(env, draws["default"])
    assert max(default.values()) <= 0.0151
    far = dict.fromkeys(default, 0.0)
    for start in draws["wide"]:
        for body, offset in offsets(env, start).items():
            assert offset <= DEFAULT_RADIUS_M + 1e-9, (body, offset)
            far[body] = max(far[body], offset)
    assert min(far.values()) > DEFAULT_RADIUS_M / 2  # every object was moved well away from its centre at least once
    for body, libero_pose in draws["default"].items():
        yaws = [turned(start[body][3], libero_pose[3]) for start in draws["wide"]]
        if any(body.startswith(box) for box in FLAT_BOXES):
            assert max(yaws) <= FLAT_BOX_YAW_DEG + 1e-6, (body, yaws)
        else:
            assert max(yaws) > 45, (body, yaws)


@pytest.mark.slow
def test_a_ring_holds_out_the_band_inside_it(draws, env) -> None:
    """A file's ring [4, 7] cm: every object between the two squares, none in the 4 cm square a
    recording within 4 cm covers."""
    for start in draws["ring"]:
        for body, offset in offsets(env, start).items():
            assert RING.min_m - 1e-9 <= offset <= RING.max_m + 1e-9, (body, offset)


def overlapping(env) -> list[tuple[str, str]]:
    """Pairs of objects whose footprints (xy boxes of all their geoms' vertices) overlap, or which touch."""
    from libero_sim import simulator

    boxes, owner = {}, {}
    for name, obj in env.env.objects_dict.items():
        ids = simulator.body_geom_ids(env, obj.root_body, rendered_only=False)
        xy = simulator.geom_vertices(env, ids)[:, :2]
        boxes[name] = (xy.min(axis=0), xy.max(axis=0))
        owner.update(dict.fromkeys(ids.tolist(), name))
    names = sorted(boxes)
    pairs = {
        (a, b)
        for i, a in enumerate(names)
        for b in names[i + 1 :]
        if np.all(boxes[a][0] < boxes[b][1]) and np.all(boxes[b][0] < boxes[a][1])
    }
    data = env.sim.data
    pairs |= {
        tuple(sorted((owner[c.geom1], owner[c.geom2])))
        for c in data.contact[: data.ncon]
        if c.geom1 in owner and c.geom2 in owner and owner[c.geom1] != owner[c.geom2]
    }
    return sorted(pairs)


@pytest.mark.slow
def test_wide_placements_keep_the_objects_true_shapes_apart(env, monkeypatch) -> None:
    """LIBERO's own separation test uses radii from the object files (2.5 cm for the 17 cm basket):
    at these seeds it lets two footprints overlap (a bottle in another, a box inside the basket);
    the placement's own test over the true shapes keeps every pair apart, untouched."""
    from libero_sim.placements import _WideRegion, wide

    seeds = (108, 128)
    for seed in seeds:
        place(env, seed, wide())
        assert overlapping(env) == [], seed
    monkeypatch.setattr(_WideRegion, "_apart", staticmethod(lambda box, others: True))
    for seed in seeds:
        place(env, seed, wide())
        assert overlapping(env), seed


@pytest.mark.slow
def test_rings_too_crowded_to_place_are_one_error_not_a_hang(env, draws, monkeypatch) -> None:
    """LIBERO's env retries a reset on any exception, so a placement that finds no room redraws the
    scene a bounded number of times, then the reset ends and the error is raised after it; the
    env's own samplers are back, and the next placement is its seed's."""
    from libero_sim import placements
    from libero_sim.placements import _WideRegion, wide

    with monkeypatch.context() as patch:
        patch.setattr(placements, "MAX_DRAWS", 2)
        patch.setattr(placements, "MAX_DEAD_ENDS", 3)
        patch.setattr(_WideRegion, "_apart", staticmethod(lambda box, others: False))  # no room anywhere
        with pytest.raises(G3VLAError, match=r"cannot place \w+ in its ring \[0.0, 0.06\] m apart .* \(3 scenes drawn\); narrow the rings"):
            place(env, SEEDS[0], wide())
    assert place(env, SEEDS[0], wide()) == draws["wide"][0]


@pytest.mark.slow
def test_wide_placements_come_to_rest_on_the_surface(env) -> None:
    """After the recorder's settle steps every object rests on the floor (its lowest point within
    millimetres of it), where it was placed, as it was turned: nothing fell, tipped or was pushed."""
    from libero_sim import simulator
    from libero_sim.episode_start import place_fresh, settle
    from libero_sim.placements import objects_start, wide, widened

    with simulator.rendering(env, on=False):
        with widened(env, wide()):
            placed = place_fresh(env, SEEDS[1])
        start = objects_start(env)
        settle(env, placed)
    rest = objects_start(env)
    for name, obj in env.env.objects_dict.items():
        lowest = simulator.geom_vertices(env, simulator.body_geom_ids(env, obj.root_body, rendered_only=False))[:, 2].min()
        assert -0.006 < lowest < 0.002, (name, lowest)  # the floor is z = 0
        body = obj.root_body
        assert np.linalg.norm(np.subtract(rest[body][:2], start[body][:2])) < 0.005, name
        assert turned(rest[body][3], start[body][3]) < 2, name


@pytest.mark.slow
def test_a_placement_is_its_seeds_whatever_reset_came_before(env, draws) -> None:
    """On one env with soft resets: a wide placement after default ones is the one drawn earlier
    from its seed, and a default placement after wide ones is what a hard reset (a fresh model)
    draws from its seed: the widened samplers are swapped in for one reset only."""
    from libero_sim.placements import wide

    assert place(env, SEEDS[0], wide()) == draws["wide"][0]
    after_wide = place(env, SEEDS[0], None)
    assert after_wide == draws["default"]
    env.env.hard_reset = True
    try:
        assert place(env, SEEDS[0], None) == after_wide
    finally:
        env.env.hard_reset = False
    assert place(env, SEEDS[3], wide()) == draws["wide"][3]


@pytest.mark.slow
def test_a_trial_record_carries_its_placement_never_a_recordings(env, tmp_path: Path) -> None:
    """A wide trial against a server: its record names the placements and holds every object's start
    (body -> [x, y, z, yaw]), the same on a second run; the recording's episode of the same number
    and seed starts elsewhere; the record reads back as a trial of its own."""
    from support.fake_policy_server import FakeServer, KnownActions

    from evaluation.protocol import trial_specs
    from evaluation.results import ResultsLog, read_results, trial_key
    from evaluation.trial import EnvPool, EvalRunConfig, run_trial
    from libero_sim.placements import wide
    from libero_sim.recording_plan import Episode, placement_seed

    named = NamedPlacement("wide", wide())
    spec = trial_specs([SUITE], [TASK], 2, placements="wide")[1]
    assert spec.init_state is None and spec.key[-1] == "wide"
    envs = EnvPool()
    envs._env, envs._key = env, (SUITE, TASK)  # the module's env, as a client keeps its task's
    with FakeServer(KnownActions()) as server:
        config = EvalRunConfig(server=server.url, out=str(tmp_path), seed=7, max_steps_override=2, placement=named)
        records = [run_trial(spec, config, envs) for _ in range(2)]
    assert records[0]["error"] is None and records[0]["placements"] == "wide"
    start = records[0]["objects_start"]
    assert start == records[1]["objects_start"]
    assert set(start) == set(region_centres(env)) and all(len(v) == 4 for v in start.values())
    recorded = place(env, placement_seed(7, Episode(SUITE, TASK, spec.trial, None), 0), wide())
    assert min(np.linalg.norm(np.subtract(start[b][:2], recorded[b][:2])) for b in start) > 0.001
    with ResultsLog(tmp_path) as log:
        log.append(records[0])
        log.append({**records[0], "placements": "benchmark"})  # another trial: trial 1 from init state 1
    keys = [trial_key(r) for r in read_results(tmp_path)]
    assert keys == [(SUITE, TASK, 1, "none", (), "wide"), (SUITE, TASK, 1, "none", (), "benchmark")]
    old = {k: v for k, v in records[0].items() if k != "placements"}  # a record written before placements
    assert trial_key(old)[-1] == "benchmark"

"""Where the objects of a LIBERO scene start: the placement choices a recording or an evaluation
takes, and the widened regions that `wide` and placement files draw from with LIBERO's own samplers.

The choices (one name each, defined here and nowhere else):

- `benchmark`: the task's packaged init states (what the benchmark evaluates on);
- `fresh`: the environment's own seeded reset (LIBERO's region samplers over the BDDL regions; in
  libero_object they put the picked object at its region's centre);
- `wide`: every movable object anywhere in a square of half-width R (`--placement-radius`, default
  DEFAULT_RADIUS_M) around its region's centre, with a random yaw;
- a JSON file of rings (`PlacementBands`): per object class or name, the band of distances from the
  region's centre, so an evaluation can hold out a band the demonstrations never covered.

Distances are Chebyshev (max(|dx|, |dy|)), so `wide` at R is exactly the ring [0, R], and a ring
[0.04, 0.07] is the square of half-width 7 cm less the 4 cm one: it never overlaps a recording made
within 4 cm. A region with a y range of several rectangles widens each about its own centre.

How it is drawn: the env's own reset runs with each movable object's LIBERO sampler (robosuite's
`ObjectPositionSampler` family: `TableRegionSampler`, `Libero100TableRegionSampler`, the
`MultiRegionRandomSampler` they derive from) swapped for a copy of itself whose class adds
`_WideRegion` in front: the centre's offset is drawn in the ring (rejection over uniform draws in
the outer square), LIBERO's own sample loop then keeps the height (the object's bottom on the
surface), LIBERO's orientation and its separation test, and the copy turns the object about the
vertical by a yaw drawn in [-yaw_deg, yaw_deg]. LIBERO's separation test uses radii from the object
files that are far smaller than some objects (2.5 cm for the 17 cm basket), harmless at LIBERO's
5 cm regions but not across wide ones, so the copy also redraws until the object's true footprint
(its geoms' vertices, in the drawn orientation) overlaps no footprint placed before it. An object
left no room by those before it (MAX_DRAWS draws) raises LIBERO's RandomizationError, on which its
env redraws the whole scene; after MAX_DEAD_ENDS such scenes the reset is let finish and `widened`
raises one error (LIBERO's env retries a reset on every exception, so none can leave it earlier).
Every draw comes from NumPy's global generator, which `env.seed` seeds, so a placement is a function of the
seed alone. The samplers are swapped only for the one reset and put back after it, and that reset
is soft (the model is kept, so the swapped samplers are the ones it uses): a default episode after
a wide one, and a wide one after a default one, place as on a fresh env.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
from pydantic import Field

from cache_schemas.errors import G3VLAError, read_json_file
from cache_schemas.validation import parse, schema
from libero_sim.seed_streams import stream

if TYPE_CHECKING:
    from libero.libero.envs import OffScreenRenderEnv
    from libero.libero.envs.env_wrapper import ControlEnv

BENCHMARK, FRESH, WIDE = "benchmark", "fresh", "wide"
RECORDING_CHOICES = (FRESH, BENCHMARK, WIDE)  # besides a JSON file; the recorder's default first
EVALUATION_CHOICES = (BENCHMARK, FRESH, WIDE)  # the protocol's default first
RECORDING_DEFAULT, EVALUATION_DEFAULT = RECORDING_CHOICES[0], EVALUATION_CHOICES[0]
# The default half-width of `wide`: larger than the picked object itself (4-8 cm across in
# libero_object) and than what a grasp tolerates (the gripper opens 8 cm), so a policy that replays
# the benchmark's trajectories misses, and smaller than half the spacing of libero_object's regions
# (11 cm or more between neighbouring centres), so the scene keeps LIBERO's layout and its objects stay
# in the arm's reach (README, "Where objects start").
DEFAULT_RADIUS_M = 0.06
# The largest half-width a ring may have: LIBERO's tables are 0.8 m across, so a square wider than
# one puts objects off the table (or out of the arm's reach) from any region's centre.
MAX_RADIUS_M = 0.4
# The --placement-radius option of record-libero and g3vla-eval (click.option's keyword arguments).
RADIUS_OPTION = {
    "type": float,
    "default": None,
    "metavar": "METRES",
    "help": f"Half-width of wide placements' squares [default: {DEFAULT_RADIUS_M}].",
}
# The scripted grasp closes its fingers along the world's y axis (the hand keeps its start
# orientation), so a flat box turned by more than about 40 degrees puts its 7.7-8.3 cm side across
# the gripper's 8 cm opening: libero_object task 1's cream cheese, drawn at any yaw, was picked in 5
# of the 6 episodes where it was turned by at most 44 degrees (or 180 less), in none of the 6 turned
# by 61-113. So in `wide` the flat boxes of LIBERO's object set (the ones it lays down) turn by at
# most FLAT_BOX_YAW_DEG; every other object turns freely.
FLAT_BOXES = ("butter", "chocolate_pudding", "cream_cheese", "popcorn")
FLAT_BOX_YAW_DEG = 30.0
# Draws of one object before the scene is a dead end (the objects placed before it leave it no
# room), and dead ends of one reset, each redrawn whole by LIBERO's env, before the rings are
# declared too crowded to place.
MAX_DRAWS = 100
MAX_DEAD_ENDS = 50
Yaw = Annotated[float, Field(ge=0, le=180)]
Radius = Annotated[float, Field(ge=0, le=MAX_RADIUS_M)]


@schema
@dataclass(frozen=True)
class Ring:
    """Where an object's centre may start about its region's centre: Chebyshev distance in
    [min_m, max_m], turned about the vertical by up to yaw_deg either way."""

    min_m: Radius = 0.0
    max_m: Radius = DEFAULT_RADIUS_M
    yaw_deg: Yaw = 180.0


@schema
@dataclass(frozen=True)
class PlacementBands:
    """A placement file: the ring of every movable object, and of some by class ("basket") or by
    name ("basket_1"; a name wins over its class)."""

    default: Ring = Ring()
    objects: dict[str, Ring] = field(default_factory=dict)

    def ring(self, name: str, category: str) -> Ring:
        return self.objects.get(name) or self.objects.get(category) or self.default


def wide(radius_m: float = DEFAULT_RADIUS_M) -> PlacementBands:
    """The `wide` choice at a radius: every object in the square of half-width radius_m, any yaw
    but the flat boxes' (FLAT_BOX_YAW_DEG)."""
    return PlacementBands(default=Ring(0.0, radius_m), objects={box: Ring(0.0, radius_m, FLAT_BOX_YAW_DEG) for box in FLAT_BOXES})


@dataclass(frozen=True)
class NamedPlacement:
    """A placement choice as a run refers to it: its name (a choice, or a file's stem) and, for the
    widened ones, its rings (None: LIBERO's own regions, or the packaged init states)."""

    name: str
    bands: PlacementBands | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "bands": None if self.bands is None else _bands_dict(self.bands)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NamedPlacement:
        """The inverse of as_dict (for a placement that was checked when it was written)."""
        return cls(d["name"], None if d["bands"] is None else parse(PlacementBands, d["bands"], f"placement {d['name']}"))


def _bands_dict(bands: PlacementBands) -> dict[str, Any]:
    ring = lambda r: {"min_m": r.min_m, "max_m": r.max_m, "yaw_deg": r.yaw_deg}  # noqa: E731
    return {"default": ring(bands.default), "objects": {k: ring(v) for k, v in sorted(bands.objects.items())}}


def resolve(
    text: str, radius_m: float | None, where: str, choices: Sequence[str] = RECORDING_CHOICES, radius_where: str = "--placement-radius"
) -> NamedPlacement:
    """A choice or a JSON file of rings, checked; `radius_m` applies to `wide` alone (None: the default)."""
    text = text.strip()
    if radius_m is not None and text != WIDE:
        raise G3VLAError(f"{radius_where} applies to {where} {WIDE} only, not {text!r}")
    if text == WIDE:
        radius = DEFAULT_RADIUS_M if radius_m is None else radius_m
        if not (math.isfinite(radius) and 0 <= radius <= MAX_RADIUS_M):
            raise G3VLAError(f"{radius_where} {radius}: a half-width in metres, 0 to {MAX_RADIUS_M} (LIBERO's tables are 0.8 m across)")
        return NamedPlacement(WIDE, wide(radius))
    if text in choices:
        return NamedPlacement(text)
    path = Path(text)
    if path.suffix != ".json" or not path.is_file():
        raise G3VLAError(f"{where} {text!r}: not a choice ({', '.join(choices)}) nor a JSON file of rings")
    if path.stem in (*RECORDING_CHOICES, *EVALUATION_CHOICES):
        raise G3VLAError(f"{path}: its name {path.stem!r} is a placement choice's; rename the file")
    bands = parse(PlacementBands, read_json_file(path, where), str(path))
    for key, ring in [("default", bands.default), *((f"objects.{k}", r) for k, r in bands.objects.items())]:
        if ring.min_m > ring.max_m or 0 < ring.min_m == ring.max_m:  # a ring of no width is never drawn
            raise G3VLAError(f"{path}: {key}: a ring is min_m < max_m, or both 0 (got min_m {ring.min_m}, max_m {ring.max_m})")
    return NamedPlacement(path.stem, bands)


def check_on_tasks(named: NamedPlacement, tasks: Sequence[tuple[str, int]], where: str) -> None:
    """Every name in a placement file is an object class of LIBERO's (so one file serves every
    task) or the name of an object of one of the tasks."""
    if named.bands is None:
        return
    from libero_sim import simulator

    here: set[str] = set()
    for suite, task_id in tasks:
        for category, names in simulator.task_objects(suite, task_id).items():
            here |= {category, *names}
    unknown = sorted(set(named.bands.objects) - here - simulator.object_classes())
    if unknown:
        raise G3VLAError(
            f"{where} {named.name}: {', '.join(unknown)} names no LIBERO object class nor an object of "
            f"{', '.join(f'{s}:{t}' for s, t in tasks)} (theirs: {', '.join(sorted(here))})"
        )


def trial_seed(seed: int, suite: str, task_id: int, trial: int) -> int:
    """The env seed of evaluation trial `trial`'s placement: its own stream ("eval" first), so it is
    the same on every run and machine, and never a recording's (recording_plan.placement_seed)."""
    return int(stream("eval", seed, suite, task_id, trial).generate_state(1)[0])


def objects_start(env: OffScreenRenderEnv | ControlEnv) -> dict[str, list[float]]:
    """Where the task's movable objects are now: body -> [x, y, z, yaw], metres and radians (yaw:
    `heading`)."""
    from libero_sim import simulator

    positions = simulator.free_body_positions(env, env.get_sim_state())
    out = {}
    for body, position in positions.items():
        out[body] = [*(round(float(v), 6) for v in position), round(heading(env.sim.data.body_xmat[env.sim.model.body_name2id(body)]), 6)]
    return out


def heading(xmat: np.ndarray) -> float:
    """The yaw of a body from its rotation matrix (row-major 3x3): the horizontal direction of its x
    axis, or of its y axis when x points within 45 degrees of the vertical (an object LIBERO stands
    up). One rule per pose, so a turn about the vertical changes the heading by the turn."""
    rotation = np.asarray(xmat, dtype=np.float64).reshape(3, 3)
    axis = rotation[:, 0] if abs(rotation[2, 0]) < math.sqrt(0.5) else rotation[:, 1]
    return float(math.atan2(axis[1], axis[0]))


@dataclass
class _Reset:
    """What the widened samplers of one reset share: its dead ends so far, and why it gave up."""

    dead_ends: int = 0
    failure: str | None = None


class _WideRegion:
    """In front of a LIBERO region sampler's class: draws the object's centre in its ring about the
    region's centre, turns it by a drawn yaw, and redraws until its footprint overlaps none placed
    before it. Set by `_widened_copy`: ring, footprints (name -> body-frame vertices), reset."""

    ring: Ring
    footprints: dict[str, np.ndarray]
    reset: _Reset

    def _sample_x(self, object_horizontal_radius: float) -> float:
        # The centre itself is drawn (LIBERO's boundary inset is for its 5 cm regions), x and y
        # together so the ring's hole can be rejected; _sample_y hands out the y of the same draw.
        (x_lo, x_hi), (y_lo, y_hi) = self.x_ranges[self.idx], self.y_ranges[self.idx]
        while True:
            dx, dy = np.random.uniform(-self.ring.max_m, self.ring.max_m, 2)
            if max(abs(dx), abs(dy)) >= self.ring.min_m:
                break
        self._drawn_y = (y_lo + y_hi) / 2 + dy
        return (x_lo + x_hi) / 2 + dx

    def _sample_y(self, object_horizontal_radius: float) -> float:
        return self._drawn_y

    def sample(self, fixtures: dict | None = None, reference: Any = None, on_top: bool = True) -> dict:
        from robosuite.utils.errors import RandomizationError

        before = [self._box(name, entry) for name, entry in (fixtures or {}).items() if name in self.footprints]
        placed: dict = {}
        for _ in range(MAX_DRAWS):
            try:
                placed = super().sample(fixtures, reference, on_top)
            except RandomizationError:  # LIBERO's own separation test failed 5000 times
                continue
            for obj in self.mujoco_objects:
                pos, quat, _ = placed[obj.name]
                placed[obj.name] = (pos, yawed(quat, math.radians(np.random.uniform(-self.ring.yaw_deg, self.ring.yaw_deg))), obj)
            if all(self._apart(self._box(obj.name, placed[obj.name]), before) for obj in self.mujoco_objects):
                return placed
        self.reset.dead_ends += 1
        if self.reset.dead_ends < MAX_DEAD_ENDS:
            raise RandomizationError(f"{self.name}: no room in its ring")  # LIBERO's env redraws the scene
        # LIBERO's env retries a reset on any exception, so the reset ends, and `widened` refuses it.
        names = ", ".join(obj.name for obj in self.mujoco_objects)
        self.reset.failure = (
            f"cannot place {names} in its ring [{self.ring.min_m}, {self.ring.max_m}] m apart from the objects placed "
            f"before it ({MAX_DEAD_ENDS} scenes drawn); narrow the rings"
        )
        return placed or super().sample(fixtures, reference, on_top)

    @staticmethod
    def _apart(box: tuple[np.ndarray, np.ndarray], others: list[tuple[np.ndarray, np.ndarray]]) -> bool:
        """A footprint (the xy box of an object's vertices in its drawn pose) overlaps none of `others`."""
        lo, hi = box
        return not any(np.all(lo < other_hi) and np.all(other_lo < hi) for other_lo, other_hi in others)

    def _box(self, name: str, entry: tuple) -> tuple[np.ndarray, np.ndarray]:
        pos, quat, _ = entry
        xy = (self.footprints[name] @ rotation(quat).T)[:, :2] + np.asarray(pos)[:2]
        return xy.min(axis=0), xy.max(axis=0)


def yawed(quat: np.ndarray, yaw: float) -> np.ndarray:
    """A MuJoCo quaternion (w, x, y, z: what LIBERO writes into the free joint) turned by `yaw` about the world's vertical."""
    import mujoco

    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]), np.asarray(quat, dtype=np.float64))
    return out


def rotation(quat: np.ndarray) -> np.ndarray:
    """The 3x3 rotation of a MuJoCo quaternion (w, x, y, z)."""
    import mujoco

    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, dtype=np.float64))
    return out.reshape(3, 3)


@functools.cache
def _wide_class(cls: type) -> type:
    return type(f"Wide{cls.__name__}", (_WideRegion, cls), {})


def _footprints(env: OffScreenRenderEnv | ControlEnv) -> dict[str, np.ndarray]:
    """Every entity's vertices (all its geoms, collision ones included) in its root body's frame."""
    from libero_sim import simulator

    inner, data = env.env, env.sim.data
    out = {}
    for name, entity in {**inner.objects_dict, **inner.fixtures_dict}.items():
        body = env.sim.model.body_name2id(entity.root_body)
        world = simulator.geom_vertices(env, simulator.body_geom_ids(env, entity.root_body, rendered_only=False))
        out[name] = (world - data.body_xpos[body]) @ data.body_xmat[body].reshape(3, 3)
    return out


@contextlib.contextmanager
def widened(env: OffScreenRenderEnv | ControlEnv, bands: PlacementBands | None) -> Iterator[None]:
    """Inside, the env's resets place its movable objects in `bands`' rings (None: LIBERO's own
    regions, nothing changed), softly. Each movable object's sampler is a widened copy of its own;
    the originals, and the env's reset mode, are back afterwards."""
    if bands is None:
        yield
        return
    inner = env.env
    initializer = inner.placement_initializer
    original, hard = dict(initializer.samplers), inner.hard_reset
    category = {n: c for c, names in inner.parsed_problem["objects"].items() for n in names}
    footprints, reset = _footprints(env), _Reset()
    try:
        for key, sampler in original.items():
            objects = [obj.name for obj in sampler.mujoco_objects]
            if all(n in inner.objects_dict for n in objects):  # fixtures stay where LIBERO puts them
                rings = {bands.ring(n, category.get(n, n)) for n in objects}
                initializer.samplers[key] = _widened_copy(sampler, rings.pop() if len(rings) == 1 else bands.default, footprints, reset)
        inner.hard_reset = False  # a hard reset would rebuild the model, and with it the samplers
        yield
    finally:
        initializer.samplers.clear()
        initializer.samplers.update(original)
        inner.hard_reset = hard
    if reset.failure is not None:
        raise G3VLAError(reset.failure)


def _widened_copy(sampler: Any, ring: Ring, footprints: dict[str, np.ndarray], reset: _Reset) -> Any:
    wide_sampler = copy.copy(sampler)
    wide_sampler.__class__ = _wide_class(type(sampler))
    wide_sampler.ring, wide_sampler.footprints, wide_sampler.reset = ring, footprints, reset
    return wide_sampler

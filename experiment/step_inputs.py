"""What each kind of step is given: a frozen dataclass of its inputs (what determines its output,
hashed into its key) and one of its options (how it runs: not hashed), both built by the plan
(experiment/plan.py) and read by the step's action (data_steps.py, training.py, evaluating.py) by
attribute. Both are written into the step's `step.json` as `dataclasses.asdict` gives them.

A step's key hashes `keyed(inputs)`: every field, in JSON, the keys of the steps it reads included
(`deps`). The rule for changing them (experiment/steps.py's FORMAT):

- A new input is a new field, keyed always: every step of that kind gets a new key, and old
  folders are left as they are, never reused for what they did not compute.
- An input whose meaning changes while its value does not (the same field read differently, an
  output written in another layout) raises `steps.FORMAT`, which gives every step a new key.
- No field is left out of the key "while it has its old value" to keep old keys: that makes one
  key mean two things as soon as the old value and the new default part.

The exceptions, kept because committed results name their folders by these keys (and a step of
today with the old value computes what the old one did): the fields named in a class's
`KEYED_WHEN_SET` are left out of the key while they are None (record: `camera`, for a fixed camera;
eval: `camera_shifts` for `none` alone, `withhold` for nothing withheld, `placements` for the
benchmark's init states), and a training recipe's `blind` is left out while false
(`RECIPE_KEYED_UNLESS_DEFAULT`). Add none to them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

# Recipe keys keyed only when not at this value (see the module docstring: add none).
RECIPE_KEYED_UNLESS_DEFAULT = {"blind": False}
# Run-only keys (trainer.recipe.RUN_ONLY_RECIPE_KEYS) that training keys held before they were known
# to be run-only, keyed at their default whatever the recipe says: runs that left them there keep
# their keys, and a spec that changes one keeps its runs, as the trainer's resume does.
RECIPE_KEYED_AT_DEFAULT = {"grad_accum": 1}

Task = tuple[str, int]


class StepInputs:
    """A kind of step's inputs: its kind, the lane it runs in (experiment/scheduler.py) and the keys
    of the steps whose outputs it reads."""

    KIND: ClassVar[str]
    LANE: ClassVar[str] = "data"
    KEYED_WHEN_SET: ClassVar[tuple[str, ...]] = ()

    @property
    def deps(self) -> tuple[str, ...]:
        return ()


def keyed(inputs: StepInputs) -> dict[str, Any]:
    """The inputs as the key hashes them: every field but an unset one of KEYED_WHEN_SET."""
    return {name: value for name, value in dataclasses.asdict(inputs).items() if not (name in inputs.KEYED_WHEN_SET and value is None)}


def keyed_recipe(recipe: dict[str, Any]) -> dict[str, Any]:
    """A training recipe (Recipe.as_dict) as its key holds it: without the run-only keys (those in
    RECIPE_KEYED_AT_DEFAULT at their default), and without `blind` while false."""
    from trainer.recipe import RUN_ONLY_RECIPE_KEYS  # here: reading a spec needs no torch

    keyed = {
        k: v
        for k, v in recipe.items()
        if k not in RUN_ONLY_RECIPE_KEYS and not (k in RECIPE_KEYED_UNLESS_DEFAULT and v == RECIPE_KEYED_UNLESS_DEFAULT[k])
    }
    return {**keyed, **RECIPE_KEYED_AT_DEFAULT}


@dataclass(frozen=True)
class RecordInputs(StepInputs):
    """A scripted LIBERO recording (libero_sim.recorder.record_libero)."""

    KIND: ClassVar[str] = "record"
    KEYED_WHEN_SET: ClassVar[tuple[str, ...]] = ("camera",)

    tasks: tuple[Task, ...]
    episodes_per_task: int
    placements: str | dict[str, Any]  # fresh, benchmark: a name; a widened placement: NamedPlacement.as_dict()
    keep: str
    max_steps: int
    seed: int
    size: int  # the evaluation's render size, so the policy trains on the images it is tested on
    camera: dict[str, Any] | None = None  # a moving camera's NamedShift.as_dict(); None: fixed


@dataclass(frozen=True)
class RecordOptions:
    workers: int


@dataclass(frozen=True)
class CacheInputs(StepInputs):
    """A cache build (pipeline.build) of a recording or of an existing dataset."""

    KIND: ClassVar[str] = "cache"

    data: dict[str, Any]  # {"record": its key} or {"dataset": {"path", "fingerprint", "profile"}}
    teacher: str
    options: dict[str, Any]  # the teacher's own options; a file option by its identity (plan._file_identity)
    shard_size: int
    device: str
    with_rgb: bool
    output_transform: str

    @property
    def deps(self) -> tuple[str, ...]:
        return (self.data["record"],) if "record" in self.data else ()


@dataclass(frozen=True)
class CacheOptions:
    profile: str | None  # a data.dataset's profile (a name, or a file's resolved path); None for a recording
    executor: str
    workers: int | None
    batch_size: int | None
    dataset_root: str


@dataclass(frozen=True)
class AlignInputs(StepInputs):
    """A pi3X cache aligned to a simulator-depth one (diagnostics.align.align_cache)."""

    KIND: ClassVar[str] = "align"

    teacher_cache: str  # the cache steps' keys
    gt_cache: str
    method: str

    @property
    def deps(self) -> tuple[str, ...]:
        return (self.teacher_cache, self.gt_cache)


@dataclass(frozen=True)
class TrainInputs(StepInputs):
    """A training run (trainer.train.train) and the checkpoints it writes a policy file at."""

    KIND: ClassVar[str] = "train"
    LANE: ClassVar[str] = "train"

    cache: str  # the cache (or align) step's key
    recipe: dict[str, Any]  # keyed_recipe(Recipe.as_dict()): defaults filled in, so a new trainer field makes new runs
    checkpoints: tuple[int, ...]

    @property
    def deps(self) -> tuple[str, ...]:
        return (self.cache,)


@dataclass(frozen=True)
class TrainOptions:
    recipe: dict[str, Any]  # the whole recipe the run trains (Recipe.as_dict()); results.py reads it from step.json
    dataset_root: str


@dataclass(frozen=True)
class EvalInputs(StepInputs):
    """LIBERO trials (evaluation.run.run_trials) against the policy of a run's end or checkpoint."""

    KIND: ClassVar[str] = "eval"
    LANE: ClassVar[str] = "eval"
    KEYED_WHEN_SET: ClassVar[tuple[str, ...]] = ("camera_shifts", "withhold", "placements")

    train: str  # the training step's key
    checkpoint: int | None  # None: the run's final policy
    tasks: tuple[Task, ...]
    trials_per_task: int
    seed: int
    max_steps: int | None
    videos_per_task: int
    device: str
    camera_shifts: tuple[dict[str, Any], ...] | None = None  # each NamedShift.as_dict(); None: the nominal camera alone
    withhold: tuple[tuple[str, ...], ...] | None = None  # camera sets withheld besides nothing; None: none
    withhold_trials_per_task: int | None = None  # trials per task under each withholding; None: nothing withheld
    placements: dict[str, Any] | None = None  # NamedPlacement.as_dict(); None: the benchmark's init states

    @property
    def deps(self) -> tuple[str, ...]:
        return (self.train,)


@dataclass(frozen=True)
class EvalOptions:
    clients: int


StepOptions = RecordOptions | CacheOptions | TrainOptions | EvalOptions  # an align step has none

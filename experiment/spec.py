"""An experiment spec (a JSON file in experiments/): what to record or read, how to cache it, the
recipe, the variants, the seeds and the evaluation. The dataclasses below are its schema
(cache_schemas/validation.py): unknown keys, loose types and values out of range are one-line
errors, so a typo never falls back to a default; the command line's overrides make a modified copy
(`with_overrides`).

Reading a spec checks its form only; what needs LIBERO, the recipe file or the dataset (a task the
recorder cannot do, a variant whose recipe is invalid) is checked by the plan, still before any
step runs (experiment/plan.py).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BeforeValidator

from cache_schemas.errors import G3VLAError, read_json_file
from cache_schemas.validation import Indices, NonEmpty, NonEmptyPath, NonNegative, Positive, parse, schema, validated, written_as
from libero_sim import recording_plan
from libero_sim.placements import BENCHMARK, RECORDING_DEFAULT

REPO = Path(__file__).resolve().parent.parent

Task = tuple[str, int]


def task_from_text(text: str) -> Task:
    """'libero_object:0' -> ('libero_object', 0)."""
    suite, sep, task = text.strip().partition(":")
    if not sep or not task.isdigit():
        raise ValueError("expected SUITE:ID, e.g. libero_object:0")
    return suite, int(task)


SuiteTask = Annotated[Task, written_as(task_from_text)]


@schema
@dataclass(frozen=True)
class RecordData:
    """`data.record`: scripted episodes recorded in the simulator (libero_sim.recorder.record_libero)."""

    tasks: tuple[SuiteTask, ...]
    episodes_per_task: Positive = 50
    placements: str = RECORDING_DEFAULT  # a choice of libero_sim/placements.py or a JSON file of rings
    placement_radius: float | None = None  # wide placements' half-width (None: the default)
    keep: str = recording_plan.DEFAULT_KEEP
    max_steps: int = recording_plan.MAX_STEPS
    seed: NonNegative = recording_plan.SEED
    workers: Positive = recording_plan.WORKERS
    camera_randomization: NonEmpty = "none"  # a camera shift level or a JSON file of bands (libero_sim.camera_shift)


@dataclass(frozen=True)
class DatasetData:
    """`data.dataset` (+ `data.profile`): an existing LeRobot v3 dataset."""

    path: Path
    profile: str | None = None  # a built-in profile name or a profile file; None: the recorder's layout


@schema
@dataclass(frozen=True)
class DataSource:
    """`data` as the spec writes it: {"record": {...}}, or {"dataset": PATH} with an optional "profile"."""

    record: RecordData | None = None
    dataset: NonEmptyPath | None = None
    profile: NonEmpty | None = None


def _data_source(value: Any) -> RecordData | DatasetData:
    source = validated(DataSource, value)
    if (source.record is None) == (source.dataset is None):
        raise ValueError("give either 'record' or 'dataset' (with an optional 'profile')")
    if source.record is not None:
        if source.profile is not None:
            raise ValueError("'profile' applies to a dataset; a recording has its own calibration")
        return source.record
    return DatasetData(source.dataset, source.profile)


@schema
@dataclass(frozen=True)
class CacheSpec:
    teacher: NonEmpty = "sim_depth"
    options: dict[str, Any] = field(default_factory=dict)  # the teacher's own flags, by option name
    shard_size: Positive = 64
    device: NonEmpty = "cpu"
    batch_size: Positive | None = None
    executor: Literal["serial", "local"] = "local"  # --executor ray builds on Ray
    workers: Positive | None = None


@schema
@dataclass(frozen=True)
class Variant:
    """A named training run. A built-in one by its name alone; a spec's own starts from the built-in
    `like` (default: the base recipe as it is), deep-merges `overrides` into its recipe, and may
    record its own data: `record` replaces keys of data.record (e.g. another camera_randomization)."""

    name: NonEmpty
    overrides: dict[str, Any] | None = None
    like: NonEmpty | None = None
    record: dict[str, Any] | None = None

    @property
    def built_in(self) -> bool:
        return self.overrides is None and self.like is None and self.record is None


def _variant(value: Any) -> Variant:
    """A built-in variant by its name alone; a spec's own as an object that changes something."""
    if isinstance(value, str):
        return validated(Variant, {"name": value})
    if isinstance(value, dict) and set(value) == {"name"}:
        raise ValueError("a variant of the spec's own needs overrides, like or record (a built-in one is given by its name alone)")
    return validated(Variant, value)


Checkpoints = Annotated[tuple[Positive, ...], AfterValidator(lambda steps: tuple(sorted(set(steps))))]


@schema
@dataclass(frozen=True)
class EvaluationSpec:
    tasks: tuple[SuiteTask, ...] | None = None  # None: the recorded tasks
    trials_per_task: Positive = 50
    clients: Positive = 2
    max_steps: Positive | None = None  # None: the protocol's step limit of each suite
    seed: NonNegative = 7  # the protocol's (evaluation.protocol.SEED)
    videos_per_task: NonNegative = 2
    device: NonEmpty = "cpu"  # the policy server's
    checkpoints: Checkpoints = ()  # global steps whose policies are evaluated too
    # The checkpoints' evaluations (a success-vs-step curve) may be smaller than the final one, and
    # of some variants only: None means trials_per_task, and every variant.
    checkpoint_trials_per_task: Positive | None = None
    checkpoint_variants: tuple[NonEmpty, ...] | None = None
    # Each run's policy is evaluated at each of these camera shifts (levels or JSON files of bands).
    camera_shifts: tuple[NonEmpty, ...] = ("none",)
    # Each run's final policy is evaluated again with these cameras withheld (sent mid-grey, true K
    # and pose: evaluation/withhold.py), e.g. ["wrist", "agentview", "images"], on the same trials.
    withhold: tuple[NonEmpty, ...] = ()
    # The withheld evaluations may be smaller (the first N trials of each task, each paired with its
    # twin seen whole) and of some variants only: None means trials_per_task, and every variant.
    withhold_trials_per_task: Positive | None = None
    withhold_variants: tuple[NonEmpty, ...] | None = None
    # Where every trial's objects start (libero_sim/placements.py): the init states, or the trial's own draw.
    placements: NonEmpty = BENCHMARK
    placement_radius: float | None = None  # wide placements' half-width (None: the default)


@schema
@dataclass(frozen=True)
class ExperimentSpec:
    name: NonEmpty
    folder: Path  # the spec file's folder (given by the loader): relative paths are looked up there, then in the repository
    data: Annotated[RecordData | DatasetData, BeforeValidator(_data_source)]
    recipe: NonEmptyPath
    cache: CacheSpec = CacheSpec()
    recipe_overrides: dict[str, Any] = field(default_factory=dict)
    variants: tuple[Annotated[Variant, BeforeValidator(_variant)], ...] = (Variant("full"), Variant("baseline"))
    seeds: Indices = (0,)  # "seeds": N is 0..N-1
    evaluation: EvaluationSpec = EvaluationSpec()
    pi3x_checkpoint: NonEmptyPath | None = None

    def as_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self), default=str))


def load_spec(path: Path) -> ExperimentSpec:
    path = Path(path)
    return spec_from_dict(read_json_file(path, "experiment spec"), path.stem, path.resolve().parent, str(path))


def spec_from_dict(data: Any, default_name: str, folder: Path, where: str = "spec") -> ExperimentSpec:
    named = {"name": default_name, **data} if isinstance(data, dict) else data
    spec = parse(ExperimentSpec, named, where, given={"folder": str(folder)})
    check_variants(spec.variants, f"{where}: variants")
    check_seeds(spec.seeds, f"{where}: seeds")
    return spec


def with_overrides(
    spec: ExperimentSpec,
    *,
    variants: str | None = None,
    tasks: str | None = None,
    trials_per_task: int | None = None,
    seeds: int | tuple[int, ...] | None = None,
) -> ExperimentSpec:
    """The spec as the command line changes it; `--tasks` changes the recorded tasks too."""
    if variants is not None:
        defined = {v.name: v for v in spec.variants}
        names = [n.strip() for n in variants.split(",") if n.strip()]
        picked = tuple(defined.get(n, Variant(n)) for n in names)
        check_variants(picked, "--variants")
        spec = dataclasses.replace(spec, variants=picked)
        # The spec's checkpoint_variants and withhold_variants still say which variants get checkpoint
        # and withheld evaluations, among those now run.
        for field_name in ("checkpoint_variants", "withhold_variants"):
            if (chosen := getattr(spec.evaluation, field_name)) is not None:
                kept = tuple(n for n in chosen if n in names)
                spec = dataclasses.replace(spec, evaluation=dataclasses.replace(spec.evaluation, **{field_name: kept}))
    if tasks is not None:
        chosen = tuple(parse_task(t, "--tasks") for t in tasks.split(",") if t.strip())
        if not chosen:
            raise G3VLAError("--tasks names no task")
        if isinstance(spec.data, RecordData):
            spec = dataclasses.replace(spec, data=dataclasses.replace(spec.data, tasks=chosen))
        spec = dataclasses.replace(spec, evaluation=dataclasses.replace(spec.evaluation, tasks=chosen))
    if trials_per_task is not None:
        trials = parse(Positive, trials_per_task, "--trials-per-task")
        spec = dataclasses.replace(spec, evaluation=dataclasses.replace(spec.evaluation, trials_per_task=trials))
    if seeds is not None:
        # A count N is seeds 0..N-1; a tuple (from --seed) is those seeds.
        flag = "--seeds" if isinstance(seeds, int) else "--seed"
        spec = dataclasses.replace(spec, seeds=parse(Indices, seeds, flag))
        check_seeds(spec.seeds, flag)
    return spec


def resolve_path(path: Path, folder: Path) -> Path:
    """A spec's relative path: beside the spec file if it is there, else in the repository, else
    as given (relative to the working directory)."""
    if path.is_absolute():
        return path
    for base in (folder, REPO):
        if (base / path).exists():
            return (base / path).resolve()
    return path.resolve()


def parse_task(text: str, where: str) -> Task:
    return parse(SuiteTask, text, where)


def record_from_dict(value: Any, where: str) -> RecordData:
    """A recording's keys (data.record's) as RecordData."""
    return parse(RecordData, value, where)


def check_variants(variants: tuple[Variant, ...], where: str) -> None:
    """What the schema cannot say item by item: at least one variant, each name once."""
    names = [v.name for v in variants]
    if not names:
        raise G3VLAError(f"{where}: no variant to run")
    if len(set(names)) != len(names):
        raise G3VLAError(f"{where}: a variant is named twice ({', '.join(names)})")


def check_seeds(seeds: tuple[int, ...], where: str) -> None:
    if not seeds or len(set(seeds)) != len(seeds):
        raise G3VLAError(f"{where}: give distinct seeds, at least one (got {list(seeds)})")

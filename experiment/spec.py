"""An experiment spec (a JSON file in experiments/): what to record or read, how to cache it, the
recipe, the variants, the seeds and the evaluation. Unknown keys are errors, so a typo never falls
back to a default; the command line's overrides make a modified copy (`with_overrides`).

Reading a spec checks its form only; what needs LIBERO, the recipe file or the dataset (a task the
recorder cannot do, a variant whose recipe is invalid) is checked by the plan, still before any
step runs (experiment/plan.py).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cache_schemas.errors import G3VLAError, read_json_file
from libero_sim import recording_plan
from libero_sim.placements import BENCHMARK, RECORDING_DEFAULT

REPO = Path(__file__).resolve().parent.parent

Task = tuple[str, int]


@dataclass(frozen=True)
class RecordData:
    """`data.record`: scripted episodes recorded in the simulator (libero_sim.recorder.record_libero)."""

    tasks: tuple[Task, ...]
    episodes_per_task: int = 50
    placements: str = RECORDING_DEFAULT  # a choice of libero_sim/placements.py or a JSON file of rings
    placement_radius: float | None = None  # wide placements' half-width (None: the default)
    keep: str = recording_plan.DEFAULT_KEEP
    max_steps: int = recording_plan.MAX_STEPS
    seed: int = recording_plan.SEED
    workers: int = recording_plan.WORKERS
    camera_randomization: str = "none"  # a camera shift level or a JSON file of bands (libero_sim.camera_shift)


@dataclass(frozen=True)
class DatasetData:
    """`data.dataset` (+ `data.profile`): an existing LeRobot v3 dataset."""

    path: Path
    profile: str | None = None  # a built-in profile name or a profile file; None: the recorder's layout


@dataclass(frozen=True)
class CacheSpec:
    teacher: str = "sim_depth"
    options: dict[str, Any] = field(default_factory=dict)  # the teacher's own flags, by option name
    shard_size: int = 64
    device: str = "cpu"
    batch_size: int | None = None
    executor: str = "local"  # serial | local (--executor ray makes it ray)
    workers: int | None = None


@dataclass(frozen=True)
class Variant:
    """A named training run. A built-in one by its name alone; a spec's own starts from the built-in
    `like` (default: the base recipe as it is), deep-merges `overrides` into its recipe, and may
    record its own data: `record` replaces keys of data.record (e.g. another camera_randomization)."""

    name: str
    overrides: dict[str, Any] | None = None
    like: str | None = None
    record: dict[str, Any] | None = None

    @property
    def built_in(self) -> bool:
        return self.overrides is None and self.like is None and self.record is None


@dataclass(frozen=True)
class EvaluationSpec:
    tasks: tuple[Task, ...] | None = None  # None: the recorded tasks
    trials_per_task: int = 50
    clients: int = 2
    max_steps: int | None = None  # None: the protocol's step limit of each suite
    seed: int = 7  # the protocol's (evaluation.protocol.SEED)
    videos_per_task: int = 2
    device: str = "cpu"  # the policy server's
    checkpoints: tuple[int, ...] = ()  # global steps whose policies are evaluated too
    # The checkpoints' evaluations (a success-vs-step curve) may be smaller than the final one, and
    # of some variants only: None means trials_per_task, and every variant.
    checkpoint_trials_per_task: int | None = None
    checkpoint_variants: tuple[str, ...] | None = None
    # Each run's policy is evaluated at each of these camera shifts (levels or JSON files of bands).
    camera_shifts: tuple[str, ...] = ("none",)
    # Each run's final policy is evaluated again with these cameras withheld (sent mid-grey, true K
    # and pose: evaluation/withhold.py), e.g. ["wrist", "agentview", "images"], on the same trials.
    withhold: tuple[str, ...] = ()
    # Where every trial's objects start (libero_sim/placements.py): the init states, or the trial's own draw.
    placements: str = BENCHMARK
    placement_radius: float | None = None  # wide placements' half-width (None: the default)


@dataclass(frozen=True)
class ExperimentSpec:
    name: str
    folder: Path  # the spec file's folder: relative paths are looked up there, then in the repository
    data: RecordData | DatasetData
    recipe: Path
    cache: CacheSpec = CacheSpec()
    recipe_overrides: dict[str, Any] = field(default_factory=dict)
    variants: tuple[Variant, ...] = (Variant("full"), Variant("baseline"))
    seeds: tuple[int, ...] = (0,)
    evaluation: EvaluationSpec = EvaluationSpec()
    pi3x_checkpoint: Path | None = None

    def as_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self), default=str))


TOP_KEYS = ("name", "data", "cache", "recipe", "recipe_overrides", "variants", "seeds", "evaluation", "pi3x_checkpoint")


def load_spec(path: Path) -> ExperimentSpec:
    path = Path(path)
    return spec_from_dict(read_json_file(path, "experiment spec"), path.stem, path.resolve().parent)


def spec_from_dict(data: Any, default_name: str, folder: Path) -> ExperimentSpec:
    top = _object(data, "spec", TOP_KEYS, required=("data", "recipe"))
    return ExperimentSpec(
        name=_str(top.get("name", default_name), "name"),
        folder=folder,
        data=_data(top["data"]),
        recipe=Path(_str(top["recipe"], "recipe")),
        cache=_cache(top.get("cache", {})),
        recipe_overrides=_object(top.get("recipe_overrides", {}), "recipe_overrides", None),
        variants=_variants(top.get("variants", ["full", "baseline"])),
        seeds=_seeds(top.get("seeds", 1), "seeds"),
        evaluation=_evaluation(top.get("evaluation", {})),
        pi3x_checkpoint=None if top.get("pi3x_checkpoint") is None else Path(_str(top["pi3x_checkpoint"], "pi3x_checkpoint")),
    )


def with_overrides(spec: ExperimentSpec, *, variants: str | None = None, tasks: str | None = None, trials_per_task: int | None = None,
                   seeds: int | None = None) -> ExperimentSpec:
    """The spec as the command line changes it; `--tasks` changes the recorded tasks too."""
    if variants is not None:
        defined = {v.name: v for v in spec.variants}
        names = [n.strip() for n in variants.split(",") if n.strip()]
        spec = dataclasses.replace(spec, variants=_variants([defined.get(n, Variant(n)) for n in names], "--variants"))
        # The spec's checkpoint_variants still says which variants get checkpoint evaluations, among those now run.
        if (chosen := spec.evaluation.checkpoint_variants) is not None:
            kept = tuple(n for n in chosen if n in names)
            spec = dataclasses.replace(spec, evaluation=dataclasses.replace(spec.evaluation, checkpoint_variants=kept))
    if tasks is not None:
        chosen = tuple(parse_task(t, "--tasks") for t in tasks.split(",") if t.strip())
        if not chosen:
            raise G3VLAError("--tasks names no task")
        if isinstance(spec.data, RecordData):
            spec = dataclasses.replace(spec, data=dataclasses.replace(spec.data, tasks=chosen))
        spec = dataclasses.replace(spec, evaluation=dataclasses.replace(spec.evaluation, tasks=chosen))
    if trials_per_task is not None:
        spec = dataclasses.replace(spec, evaluation=dataclasses.replace(spec.evaluation, trials_per_task=_int(trials_per_task, "--trials-per-task", 1)))
    if seeds is not None:
        spec = dataclasses.replace(spec, seeds=_seeds(seeds, "--seeds"))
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
    suite, sep, task = text.strip().partition(":")
    if not sep or not task.isdigit():
        raise G3VLAError(f"{where}: {text.strip()!r} is not SUITE:ID (e.g. libero_object:0)")
    return suite, int(task)


def _data(value: Any) -> RecordData | DatasetData:
    data = _object(value, "data", ("record", "dataset", "profile"))
    if ("record" in data) == ("dataset" in data):
        raise G3VLAError("data: give either 'record' or 'dataset' (with an optional 'profile')")
    if "dataset" in data:
        profile = data.get("profile")
        return DatasetData(Path(_str(data["dataset"], "data.dataset")), None if profile is None else _str(profile, "data.profile"))
    if "profile" in data:
        raise G3VLAError("data.profile applies to data.dataset; a recording has its own calibration")
    return record_from_dict(data["record"], "data.record")


def record_from_dict(value: Any, where: str) -> RecordData:
    """A recording's keys (data.record's) as RecordData."""
    record = _object(value, where, tuple(f.name for f in dataclasses.fields(RecordData)), required=("tasks",))
    tasks = _list(record["tasks"], f"{where}.tasks")
    return RecordData(
        tasks=tuple(parse_task(_str(t, f"{where}.tasks"), f"{where}.tasks") for t in tasks),
        episodes_per_task=_int(record.get("episodes_per_task", RecordData.episodes_per_task), f"{where}.episodes_per_task", 1),
        placements=_str(record.get("placements", RecordData.placements), f"{where}.placements"),
        placement_radius=_optional_float(record.get("placement_radius"), f"{where}.placement_radius"),
        keep=_str(record.get("keep", RecordData.keep), f"{where}.keep"),
        max_steps=_int(record.get("max_steps", RecordData.max_steps), f"{where}.max_steps", 1),
        seed=_int(record.get("seed", RecordData.seed), f"{where}.seed", 0),
        workers=_int(record.get("workers", RecordData.workers), f"{where}.workers", 1),
        camera_randomization=_str(record.get("camera_randomization", RecordData.camera_randomization), f"{where}.camera_randomization"),
    )


def _cache(value: Any) -> CacheSpec:
    cache = _object(value, "cache", tuple(f.name for f in dataclasses.fields(CacheSpec)))
    executor = _str(cache.get("executor", CacheSpec.executor), "cache.executor")
    if executor not in ("serial", "local"):
        raise G3VLAError(f"cache.executor {executor!r}: expected serial or local (--executor ray builds on Ray)")
    batch_size, workers = cache.get("batch_size"), cache.get("workers")
    return CacheSpec(
        teacher=_str(cache.get("teacher", CacheSpec.teacher), "cache.teacher"),
        options=_object(cache.get("options", {}), "cache.options", None),
        shard_size=_int(cache.get("shard_size", CacheSpec.shard_size), "cache.shard_size", 1),
        device=_str(cache.get("device", CacheSpec.device), "cache.device"),
        batch_size=None if batch_size is None else _int(batch_size, "cache.batch_size", 1),
        executor=executor,
        workers=None if workers is None else _int(workers, "cache.workers", 1),
    )


def _variants(value: Any, where: str = "variants") -> tuple[Variant, ...]:
    items = []
    for item in _list(value, where):
        if isinstance(item, Variant):
            items.append(item)
        elif isinstance(item, str):
            items.append(Variant(item))
        else:
            at = f"{where}[{len(items)}]"
            v = _object(item, at, ("name", "overrides", "like", "record"), required=("name",))
            if not set(v) - {"name"}:
                raise G3VLAError(f"{at}: a variant of the spec's own needs overrides, like or record (a built-in one is given by its name alone)")
            items.append(Variant(_str(v["name"], f"{at}.name"),
                                 None if v.get("overrides") is None else _object(v["overrides"], f"variant {v['name']!r} overrides", None),
                                 None if v.get("like") is None else _str(v["like"], f"{at}.like"),
                                 None if v.get("record") is None else _object(v["record"], f"variant {v['name']!r} record", None)))
    names = [v.name for v in items]
    if not names:
        raise G3VLAError(f"{where}: no variant to run")
    if len(set(names)) != len(names):
        raise G3VLAError(f"{where}: a variant is named twice ({', '.join(names)})")
    return tuple(items)


def _seeds(value: Any, where: str) -> tuple[int, ...]:
    if isinstance(value, list):
        seeds = tuple(_int(s, where, 0) for s in value)
        if not seeds or len(set(seeds)) != len(seeds):
            raise G3VLAError(f"{where}: give distinct seeds, at least one")
        return seeds
    return tuple(range(_int(value, where, 1)))


def _evaluation(value: Any) -> EvaluationSpec:
    ev = _object(value, "evaluation", tuple(f.name for f in dataclasses.fields(EvaluationSpec)))
    tasks, max_steps = ev.get("tasks"), ev.get("max_steps")
    checkpoints = tuple(_int(k, "evaluation.checkpoints", 1) for k in _list(ev.get("checkpoints", []), "evaluation.checkpoints"))
    return EvaluationSpec(
        tasks=None if tasks is None else tuple(parse_task(_str(t, "evaluation.tasks"), "evaluation.tasks") for t in _list(tasks, "evaluation.tasks")),
        trials_per_task=_int(ev.get("trials_per_task", EvaluationSpec.trials_per_task), "evaluation.trials_per_task", 1),
        clients=_int(ev.get("clients", EvaluationSpec.clients), "evaluation.clients", 1),
        max_steps=None if max_steps is None else _int(max_steps, "evaluation.max_steps", 1),
        seed=_int(ev.get("seed", EvaluationSpec.seed), "evaluation.seed", 0),
        videos_per_task=_int(ev.get("videos_per_task", EvaluationSpec.videos_per_task), "evaluation.videos_per_task", 0),
        device=_str(ev.get("device", EvaluationSpec.device), "evaluation.device"),
        checkpoints=tuple(sorted(set(checkpoints))),
        checkpoint_trials_per_task=None if ev.get("checkpoint_trials_per_task") is None
        else _int(ev["checkpoint_trials_per_task"], "evaluation.checkpoint_trials_per_task", 1),
        checkpoint_variants=None if ev.get("checkpoint_variants") is None
        else tuple(_str(v, "evaluation.checkpoint_variants") for v in _list(ev["checkpoint_variants"], "evaluation.checkpoint_variants")),
        camera_shifts=tuple(_str(v, "evaluation.camera_shifts") for v in _list(ev.get("camera_shifts", ["none"]), "evaluation.camera_shifts")),
        withhold=tuple(_str(v, "evaluation.withhold") for v in _list(ev.get("withhold", []), "evaluation.withhold")),
        placements=_str(ev.get("placements", EvaluationSpec.placements), "evaluation.placements"),
        placement_radius=_optional_float(ev.get("placement_radius"), "evaluation.placement_radius"),
    )


def _object(value: Any, where: str, known: tuple[str, ...] | None, required: tuple[str, ...] = ()) -> dict[str, Any]:
    """`value` as a JSON object with only `known` keys (None: any) and every `required` one."""
    if not isinstance(value, dict):
        raise G3VLAError(f"{where}: expected an object, got {type(value).__name__}")
    if known is not None:
        unknown = sorted(set(value) - set(known))
        if unknown:
            raise G3VLAError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(known)})")
    missing = [k for k in required if k not in value]
    if missing:
        raise G3VLAError(f"{where}: missing {', '.join(missing)}")
    return value


def _list(value: Any, where: str) -> list:
    if not isinstance(value, list):
        raise G3VLAError(f"{where}: expected a list, got {type(value).__name__}")
    return value


def _str(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise G3VLAError(f"{where}: expected a non-empty string, got {value!r}")
    return value


def _optional_float(value: Any, where: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise G3VLAError(f"{where}: expected a number, got {value!r}")
    return float(value)


def _int(value: Any, where: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise G3VLAError(f"{where}: expected an integer, got {value!r}")
    if value < minimum:
        raise G3VLAError(f"{where}: {value} is below the least allowed, {minimum}")
    return value

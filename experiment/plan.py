"""A spec -> the experiment's steps, each keyed by its inputs (experiment/steps.py), in an order
where every step comes after the steps it reads:

    record                              (data.record, and a variant's own `record` changes; none for data.dataset)
    cache <teacher>                     the spec's cache of each recording; pi3x (and the sim_depth one
    align pi3x                          it is aligned to) when a pi3x variant is asked for
    train <variant>-seed<k>             one per (variant, seed)
    eval <variant>-seed<k>[-step<N>]    the run's policy, and its checkpoints at evaluation.checkpoints

Everything that can be checked is checked here, before any step runs: the tasks against LIBERO, each
variant's recipe by `trainer.recipe.recipe_from_dict`, the checkpoint steps, the teacher options.
Each step's inputs and options are the dataclasses of its kind (experiment/step_inputs.py).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cache_schemas.errors import G3VLAError, read_json_file
from experiment.spec import DatasetData, ExperimentSpec, RecordData, Task, Variant, record_from_dict, resolve_path
from experiment.step_inputs import (
    AlignInputs,
    CacheInputs,
    CacheOptions,
    EvalInputs,
    EvalOptions,
    RecordInputs,
    RecordOptions,
    TrainInputs,
    TrainOptions,
    keyed_recipe,
)
from experiment.steps import ExperimentStep, canonical_json
from experiment.variants import MAIN, PI3X, PI3X_ALIGNED, variant_cache, variant_recipe

if TYPE_CHECKING:
    from libero_sim.placements import NamedPlacement


@dataclass(frozen=True)
class Run:
    """One (variant, seed): its training step and its evaluation steps by checkpoint (None: the end)."""

    variant: str
    seed: int
    train: str
    evals: dict[int | None, str]
    data: str  # what it trained on (the record step's key, or the dataset's identity): a baseline is compared with its own data's


@dataclass
class Plan:
    spec: ExperimentSpec
    steps: dict[str, ExperimentStep] = field(default_factory=dict)  # by key, in run order
    runs: list[Run] = field(default_factory=list)

    def add(self, step: ExperimentStep) -> ExperimentStep:
        """The step, or the equal one already planned (two variants with one recipe share a run)."""
        return self.steps.setdefault(step.key, step)

    def folder(self, out: Path, key: str) -> Path:
        return Path(out) / self.steps[key].folder_name


def plan_experiment(spec: ExperimentSpec, out: Path) -> Plan:
    # The checks that need no LIBERO, dataset or torch first: a typo costs no waiting.
    _check_variants(spec)
    recipe = _base_recipe(spec)
    plan = Plan(spec)
    tasks = evaluation_tasks(spec)
    shifts = camera_shifts(spec, tasks)
    withhold = withheld_conditions(spec)
    placement = evaluation_placement(spec, tasks)
    for variant in spec.variants:
        data_ref, root = _data(spec, variant, plan, Path(out))
        caches = _caches(spec, plan, data_ref, root)  # equal steps are planned once (Plan.add)
        patched = variant_recipe(recipe, variant)
        cache = caches[variant_cache(variant)]
        checkpoints = checkpoints_of(spec, variant.name)
        for seed in spec.seeds:
            train = plan.add(_train_step(variant.name, seed, {**patched, "seed": seed}, cache, checkpoints, root))
            withheld = withhold if spec.evaluation.withhold_variants is None or variant.name in spec.evaluation.withhold_variants else []
            evals = {
                k: plan.add(_eval_step(spec, train, k, tasks, shifts, withheld if k is None else [], placement)).key
                for k in (None, *checkpoints)
            }
            plan.runs.append(Run(variant.name, seed, train.key, evals, canonical_json(data_ref)))
    return plan


def checkpoints_of(spec: ExperimentSpec, variant: str) -> tuple[int, ...]:
    """The checkpoint steps evaluated for a variant (evaluation.checkpoint_variants; all by default)."""
    chosen = spec.evaluation.checkpoint_variants
    return spec.evaluation.checkpoints if chosen is None or variant in chosen else ()


def _check_variants(spec: ExperimentSpec) -> None:
    """Every variant is built in or defined by the spec; the pi3x ones need the teacher's checkpoint."""
    for field_name in ("checkpoint_variants", "withhold_variants"):
        unknown = sorted(set(getattr(spec.evaluation, field_name) or ()) - {v.name for v in spec.variants})
        if unknown:
            raise G3VLAError(f"evaluation.{field_name} names {', '.join(unknown)}, which the experiment does not run")
    pi3x = sorted(v.name for v in spec.variants if variant_cache(v) != MAIN)
    if pi3x and spec.pi3x_checkpoint is None:
        raise G3VLAError(f'variant(s) {", ".join(pi3x)} need "pi3x_checkpoint": PATH (the released model.safetensors) in the spec')


def evaluation_tasks(spec: ExperimentSpec) -> tuple[Task, ...]:
    """The evaluation's tasks (default: the recorded ones), checked against LIBERO's task lists."""
    from evaluation.protocol import trial_specs

    tasks = spec.evaluation.tasks
    if tasks is None:
        if not isinstance(spec.data, RecordData):
            raise G3VLAError("evaluation.tasks is required when the data is an existing dataset")
        tasks = spec.data.tasks
    if len(set(tasks)) != len(tasks):
        raise G3VLAError("evaluation.tasks names a task twice")
    for suite, task_id in tasks:
        trial_specs(
            [suite], [task_id], spec.evaluation.trials_per_task, placements=spec.evaluation.placements
        )  # only benchmark's are counted
    return tasks


def evaluation_placement(spec: ExperimentSpec, tasks: tuple[Task, ...]) -> dict[str, Any] | None:
    """evaluation.placements resolved and checked on the tasks, as its name and rings (None: the init states)."""
    from libero_sim.placements import BENCHMARK, EVALUATION_CHOICES

    ev = spec.evaluation
    named = _placements(ev.placements, ev.placement_radius, spec.folder, "evaluation", EVALUATION_CHOICES, tasks)
    return None if named.name == BENCHMARK else named.as_dict()


def _placements(
    text: str, radius: float | None, folder: Path, where: str, choices: tuple[str, ...], tasks: Sequence[Task]
) -> NamedPlacement:
    """`<where>.placements` (a choice, or a JSON file of rings looked up like the spec's other
    paths) with `<where>.placement_radius`, checked on the tasks (libero_sim/placements.py)."""
    from libero_sim.placements import check_on_tasks, resolve

    named = resolve(_shift_path(text, folder), radius, f"{where}.placements", choices, radius_where=f"{where}.placement_radius")
    check_on_tasks(named, list(tasks), f"{where}.placements")
    return named


def camera_shifts(spec: ExperimentSpec, tasks: tuple[Task, ...]) -> list[dict[str, Any]]:
    """evaluation.camera_shifts resolved (files beside the spec) and checked on the tasks' scenes,
    each as its name and bands."""
    from libero_sim.camera_shift import check_on_scenes, resolve_shift

    shifts = [resolve_shift(_shift_path(name, spec.folder), "evaluation.camera_shifts") for name in spec.evaluation.camera_shifts]
    names = [s.name for s in shifts]
    if not names or len(set(names)) != len(names):
        raise G3VLAError(f"evaluation.camera_shifts: give distinct shifts, at least one (got {', '.join(names) or 'none'})")
    for shift in shifts:
        check_on_scenes(shift, list(tasks), "evaluation.camera_shifts")
    return [s.as_dict() for s in shifts]


def withheld_conditions(spec: ExperimentSpec) -> list[list[str]]:
    """evaluation.withhold as camera name lists (evaluation/withhold.py), each a set of cameras withheld."""
    from evaluation.withhold import parse_conditions

    ev = spec.evaluation
    if (ev.withhold_trials_per_task is not None or ev.withhold_variants is not None) and not ev.withhold:
        raise G3VLAError("evaluation.withhold_trials_per_task and withhold_variants apply to evaluation.withhold, which is empty")
    if ev.withhold_trials_per_task is not None and ev.withhold_trials_per_task > ev.trials_per_task:
        raise G3VLAError(
            f"evaluation.withhold_trials_per_task {ev.withhold_trials_per_task} is more than trials_per_task {ev.trials_per_task}: "
            "a withheld trial is one of the trials seen whole"
        )
    if not ev.withhold:
        return []
    conditions = parse_conditions(ev.withhold, "evaluation.withhold")
    if () in conditions:
        raise G3VLAError("evaluation.withhold: 'none' is the evaluation itself, which always runs; list the cameras to withhold")
    return [list(c) for c in conditions]


def _shift_path(text: str, folder: Path) -> str:
    """A camera shift level (or a placements choice) as it is; a JSON file resolved like the spec's other paths."""
    return str(resolve_path(Path(text), folder)) if text.endswith(".json") else text


def _data(spec: ExperimentSpec, variant: Variant, plan: Plan, out: Path) -> tuple[dict[str, Any], Path]:
    """What a variant's caches are built from (the record step's key, or the dataset's identity),
    and where that dataset is, or will be once recorded."""
    if isinstance(spec.data, RecordData):
        data = spec.data
        if variant.record is not None:
            data = _record_changes(data, variant)
        record = plan.add(_record_step(data, spec.folder))
        return {"record": record.key}, (out / record.folder_name / "dataset").resolve()
    if variant.record is not None:
        raise G3VLAError(f"variant {variant.name!r}: 'record' changes a recording, and the spec's data is an existing dataset")
    from cache_schemas.fingerprint import dataset_fingerprint, profile_feature_keys
    from pipeline.datasets import resolve_dataset

    root, profile = resolve_dataset(str(resolve_path(spec.data.path, spec.folder)), _profile_arg(spec.data, spec.folder))
    attrs = {k: v for k, v in json.loads(json.dumps(profile.as_attrs())).items() if k != "origin"}  # where its file lies does not matter
    fingerprint = dataset_fingerprint(root, profile_feature_keys(profile.as_attrs()))
    return {"dataset": {"path": str(root.resolve()), "fingerprint": fingerprint, "profile": attrs}}, root.resolve()


def _record_changes(data: RecordData, variant: Variant) -> RecordData:
    """data.record with a variant's `record` keys replaced (the keys of data.record only)."""
    known = {f.name for f in dataclasses.fields(RecordData)} - {"tasks"}
    unknown = sorted(set(variant.record) - known)
    if unknown:
        raise G3VLAError(f"variant {variant.name!r} record: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    return record_from_dict({**_record_dict(data), **variant.record}, f"variant {variant.name!r} record")


def _profile_arg(data: DatasetData, folder: Path) -> str | None:
    """A built-in profile's name as it is; a profile file resolved like the spec's other paths."""
    if data.profile is None or not data.profile.endswith(".json"):
        return data.profile
    return str(resolve_path(Path(data.profile), folder))


def _record_dict(data: RecordData) -> dict[str, Any]:
    """data.record as the spec writes it."""
    d = dataclasses.asdict(data)
    d["tasks"] = [f"{suite}:{task_id}" for suite, task_id in data.tasks]
    return d


def _record_step(data: RecordData, folder: Path) -> ExperimentStep:
    from evaluation.protocol import IMAGE_SIZE
    from libero_sim.camera_shift import check_on_scenes, resolve_shift
    from libero_sim.placements import RECORDING_CHOICES
    from libero_sim.recording_plan import check_keep, check_max_steps, check_task

    tasks = [check_task(suite, task_id) for suite, task_id in data.tasks]
    if len(set(tasks)) != len(tasks):
        raise G3VLAError("data.record.tasks names a task twice")
    placement = _placements(data.placements, data.placement_radius, folder, "data.record", RECORDING_CHOICES, tasks)
    check_keep(data.keep, "data.record.keep")
    check_max_steps(data.max_steps, "data.record.max_steps")
    # The recorded size is the evaluation's render size, so the policy trains on the images it is tested on.
    camera = resolve_shift(_shift_path(data.camera_randomization, folder), "data.record.camera_randomization")
    name = "libero"
    if camera.shift.moves:
        check_on_scenes(camera, tasks, "data.record.camera_randomization")
        name += f"-camera-{camera.name}"
    if placement.bands is not None:
        name += f"-placements-{placement.name}"
    # A widened placement by its name and rings; fresh and benchmark by name, as keys had them before.
    inputs = RecordInputs(
        tasks=tuple(tasks),
        episodes_per_task=data.episodes_per_task,
        placements=placement.name if placement.bands is None else placement.as_dict(),
        keep=data.keep,
        max_steps=data.max_steps,
        seed=data.seed,
        size=IMAGE_SIZE,
        camera=camera.as_dict() if camera.shift.moves else None,
    )
    return ExperimentStep(name, inputs, RecordOptions(workers=data.workers))


def _caches(spec: ExperimentSpec, plan: Plan, data_ref: dict[str, Any], root: Path) -> dict[str, ExperimentStep]:
    """The caches the variants train on, by variant_cache's names."""
    main = plan.add(_cache_step(spec, spec.cache.teacher, spec.cache.options, data_ref, root))
    caches = {MAIN: main}
    wanted = {variant_cache(v) for v in spec.variants}
    if wanted & {PI3X, PI3X_ALIGNED}:
        caches[PI3X] = plan.add(_cache_step(spec, "pi3x", {"checkpoint": str(spec.pi3x_checkpoint)}, data_ref, root))
    if PI3X_ALIGNED in wanted:
        # Aligned to simulator depth: the spec's own cache when it is one, else one made for this.
        gt = main if spec.cache.teacher == "sim_depth" else plan.add(_cache_step(spec, "sim_depth", {}, data_ref, root))
        from diagnostics.align import METHOD

        caches[PI3X_ALIGNED] = plan.add(ExperimentStep("pi3x", AlignInputs(teacher_cache=caches[PI3X].key, gt_cache=gt.key, method=METHOD)))
    return caches


def _cache_step(spec: ExperimentSpec, teacher: str, options: dict[str, Any], data_ref: dict[str, Any], root: Path) -> ExperimentStep:
    from teacher.registry import TeacherSpec

    own = TeacherSpec(teacher, options).own_options()  # an unknown option, or another teacher's, is an error here
    resolved = {
        name: _file_identity(value, spec.folder) if _is_path_option(teacher, name) and value is not None else value
        for name, value in own.items()
    }
    inputs = CacheInputs(
        data=data_ref,
        teacher=teacher,
        options=resolved,
        shard_size=spec.cache.shard_size,
        device=spec.cache.device,
        with_rgb=True,
        output_transform="none",
    )
    profile = _profile_arg(spec.data, spec.folder) if isinstance(spec.data, DatasetData) else None
    run = CacheOptions(
        profile=profile, executor=spec.cache.executor, workers=spec.cache.workers, batch_size=spec.cache.batch_size, dataset_root=str(root)
    )
    return ExperimentStep(teacher, inputs, run)


def _is_path_option(teacher: str, name: str) -> bool:
    from teacher.registry import TeacherSpec

    return any(o.name == name and o.kind in ("path", "checkpoint") for o in TeacherSpec(teacher).plugin.options)


def _file_identity(value: Any, folder: Path) -> dict[str, Any] | str:
    """A file option (a checkpoint) as the key sees it: where it is, its size and modification time
    (hashing gigabytes on every run would cost more than the check is worth; the build itself
    refuses to resume a cache made from another checkpoint). A Hub snapshot folder is its files';
    an hf://REPO@REVISION checkpoint is its name."""
    from teacher.weights import parse_hub

    if parse_hub(str(value)) is not None:
        return str(value)
    path = resolve_path(Path(value), folder)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file())
        return {"path": str(path), "files": {p.name: [p.stat().st_size, p.stat().st_mtime_ns] for p in files}}
    if not path.is_file():
        raise G3VLAError(f"no file at {path} (a teacher option of the spec)")
    stat = path.stat()
    return {"path": str(path), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def _base_recipe(spec: ExperimentSpec) -> dict[str, Any]:
    from experiment.variants import deep_merge

    path = resolve_path(spec.recipe, spec.folder)
    recipe = read_json_file(path, "recipe", " (looked beside the spec, in the repository and in the working directory)")
    if not isinstance(recipe, dict) or not isinstance(recipe.get("stages"), list) or not recipe["stages"]:
        raise G3VLAError(f"recipe {path}: expected an object with a list of stages")
    return deep_merge(recipe, spec.recipe_overrides)


def _train_step(
    variant: str, seed: int, recipe_dict: dict[str, Any], cache: ExperimentStep, checkpoints: tuple[int, ...], root: Path
) -> ExperimentStep:
    """The recipe's seed is the run's seed."""
    from trainer.recipe import recipe_from_dict

    name = f"{variant}-seed{seed}"
    recipe = recipe_from_dict(recipe_dict, f"variant {variant!r}'s recipe")
    check_checkpoints(recipe, checkpoints, name)
    full = recipe.as_dict()
    inputs = TrainInputs(cache=cache.key, recipe=keyed_recipe(full), checkpoints=checkpoints)
    return ExperimentStep(name, inputs, TrainOptions(recipe=full, dataset_root=str(root)))


def check_checkpoints(recipe, checkpoints: tuple[int, ...], name: str) -> None:
    """Each checkpoint step must be one the trainer saves (every checkpoint_every steps and at the
    end of each stage) and come before the run's end, whose policy is evaluated anyway."""
    ends, total = [], 0
    for stage in recipe.stages:
        total += stage.steps
        ends.append(total)
    for k in checkpoints:
        if k >= total or (k % recipe.checkpoint_every and k not in ends):
            raise G3VLAError(
                f"evaluation.checkpoints: step {k} is not a checkpoint of run {name} (it saves every {recipe.checkpoint_every} "
                f"steps and at its stage ends {ends}, and trains {total} steps)"
            )


def _eval_step(
    spec: ExperimentSpec,
    train: ExperimentStep,
    checkpoint: int | None,
    tasks: tuple[Task, ...],
    shifts: list[dict[str, Any]],
    withhold: list[list[str]],
    placement: dict[str, Any] | None,
) -> ExperimentStep:
    ev = spec.evaluation
    trials = ev.trials_per_task if checkpoint is None or ev.checkpoint_trials_per_task is None else ev.checkpoint_trials_per_task
    inputs = EvalInputs(
        train=train.key,
        checkpoint=checkpoint,
        tasks=tasks,
        trials_per_task=trials,
        seed=ev.seed,
        max_steps=ev.max_steps,
        videos_per_task=ev.videos_per_task,
        device=ev.device,
        camera_shifts=None if [s["name"] for s in shifts] == ["none"] else tuple(shifts),
        withhold=tuple(map(tuple, withhold)) or None,
        withhold_trials_per_task=(ev.withhold_trials_per_task or trials) if withhold else None,
        placements=placement,
    )
    name = train.name if checkpoint is None else f"{train.name}-step{checkpoint}"
    return ExperimentStep(name, inputs, EvalOptions(clients=ev.clients))

"""The data steps' actions, each the existing commands' own function: record (`g3vla-cache
record-libero`), cache (`g3vla-cache build`), align (`g3vla-cache align`). Each resumes by itself:
the recorder from `<dataset>.parts/`, the build from its done shards; an align is redone whole."""

from __future__ import annotations

import shutil
import sys

from experiment.context import Context
from experiment.step_inputs import AlignInputs, CacheInputs, CacheOptions, RecordInputs, RecordOptions
from experiment.steps import ExperimentStep

DATASET, CACHE = "dataset", "cache"


def record(step: ExperimentStep, ctx: Context) -> None:
    from cache_schemas.lerobot_dataset import is_lerobot_dataset
    from libero_sim.camera_shift import NamedShift
    from libero_sim.placements import NamedPlacement
    from libero_sim.recorder import record_libero

    i: RecordInputs = step.inputs
    options: RecordOptions = step.options
    root = ctx.folder(step.key) / DATASET
    if is_lerobot_dataset(root):  # recorded, killed before the done marker
        return
    camera = NamedShift("none") if i.camera is None else NamedShift.from_dict(i.camera)
    placements = NamedPlacement.from_dict(i.placements) if isinstance(i.placements, dict) else i.placements  # fresh, benchmark: a name
    record_libero(
        root,
        tasks=list(i.tasks),
        episodes_per_task=i.episodes_per_task,
        placements=placements,
        keep=i.keep,
        max_steps=i.max_steps,
        size=i.size,
        seed=i.seed,
        workers=options.workers,
        progress=ctx.progress,
        camera=camera,
    )


def cache(step: ExperimentStep, ctx: Context) -> None:
    from pipeline.build import BuildConfig
    from pipeline.datasets import resolve_dataset
    from pipeline.executors import make_executor
    from teacher.base import BuildTarget
    from teacher.registry import TeacherSpec

    i: CacheInputs = step.inputs
    o: CacheOptions = step.options
    root, profile = resolve_dataset(o.dataset_root, o.profile)
    options = {name: value["path"] if isinstance(value, dict) else value for name, value in i.options.items()}  # file options by path
    teacher = TeacherSpec(i.teacher, options, BuildTarget(device=i.device))
    config = BuildConfig(
        dataset_root=root,
        profile=profile,
        out=ctx.folder(step.key) / CACHE,
        teacher=teacher,
        output_transform=i.output_transform,
        shard_size=i.shard_size,
        with_rgb=i.with_rgb,
    )
    executor, extra = o.executor, {}
    if ctx.executor == "ray":
        executor, extra = "ray", {"address": ctx.address, "num_gpus_per_worker": 1.0 if i.device.startswith("cuda") else 0.0}
    report = make_executor(executor, config, workers=o.workers, batch_size=o.batch_size, progress=ctx.progress, **extra).build()
    if report.frames:
        print(report.summary(), file=sys.stderr)


def align(step: ExperimentStep, ctx: Context) -> None:
    from cache_schemas.format import open_cache
    from diagnostics.align import align_cache

    i: AlignInputs = step.inputs
    out = ctx.folder(step.key) / CACHE
    partial = out.with_name(CACHE + ".partial")  # align_cache writes a new folder; an interrupted one is redone
    shutil.rmtree(partial, ignore_errors=True)
    if not out.exists():
        teacher, gt = (open_cache(ctx.folder(key) / CACHE) for key in (i.teacher_cache, i.gt_cache))
        align_cache(teacher, gt, partial, progress=ctx.progress)
        partial.rename(out)

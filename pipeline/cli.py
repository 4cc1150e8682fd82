"""`g3vla-cache`: record LIBERO or replay its demonstrations, build a teacher cache, audit it.

Every user-facing failure is a one-line `error: ...` on stderr and exit status 1.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from cache_schemas.errors import FiniteFloatRange, OneLineGroup, exit_on_user_error
from libero_sim import recording_plan
from libero_sim.placements import RADIUS_OPTION, RECORDING_CHOICES, RECORDING_DEFAULT


@click.group(cls=OneLineGroup)
def main() -> None:
    """Teacher caches of dense geometry targets for VLA training."""


@main.command("record-libero")
@click.option(
    "--out", "out", type=click.Path(path_type=Path), default=None, help="Dataset folder (default: the embedded location, data/libero)."
)
@click.option(
    "--tasks", default=None, metavar="SUITE:ID,...", help="Tasks to record, with --episodes-per-task each (else --episodes over --suites)."
)
@click.option("--episodes-per-task", type=click.IntRange(min=1), default=None, help="Episodes of each of --tasks.")
@click.option(
    "--episodes",
    type=click.IntRange(min=1),
    default=recording_plan.EPISODES,
    show_default=True,
    help="Episodes to record, cycling over the pick-and-place tasks of --suites.",
)
@click.option("--suites", default=",".join(recording_plan.SUITES), show_default=True)
@click.option(
    "--placements",
    default=RECORDING_DEFAULT,
    show_default=True,
    metavar="|".join((*RECORDING_CHOICES, "RINGS.json")),
    help="fresh: objects placed by the env's own seeded reset, never a packaged init state (which evaluation uses); benchmark: the "
    "packaged init states; wide: every movable object within --placement-radius of its region's centre, any yaw; or a JSON file of rings.",
)
@click.option("--placement-radius", **RADIUS_OPTION)
@click.option(
    "--keep",
    type=click.Choice(recording_plan.KEEP_CHOICES),
    default=recording_plan.DEFAULT_KEEP,
    show_default=True,
    help="successful: a failed episode is tried again from a new placement; all: every episode is kept.",
)
@click.option("--workers", type=click.IntRange(min=1), default=recording_plan.WORKERS, show_default=True, help="Recording processes.")
@click.option(
    "--camera-randomization",
    "camera",
    default="none",
    show_default=True,
    metavar="LEVEL|SPEC.json",
    help="Move the agentview camera once per episode: none, small, medium, large, or a JSON file of bands.",
)
@click.option("--max-steps", type=click.IntRange(min=1), default=recording_plan.MAX_STEPS, show_default=True)
@click.option("--seed", type=click.IntRange(min=0), default=recording_plan.SEED, show_default=True)
@click.option("--quiet", is_flag=True, help="No progress bars.")
@exit_on_user_error
def record_libero_cmd(
    out: Path | None,
    tasks: str | None,
    episodes_per_task: int | None,
    episodes: int,
    suites: str,
    placements: str,
    placement_radius: float | None,
    keep: str,
    workers: int,
    camera: str,
    max_steps: int,
    seed: int,
    quiet: bool,
) -> None:
    """Record scripted LIBERO demonstrations in the simulator into a LeRobot v3 dataset (skipped if
    it exists; an interrupted recording resumes)."""
    from cache_schemas.lerobot_dataset import is_lerobot_dataset
    from libero_sim import placements as placement_choices
    from libero_sim.camera_shift import resolve_shift
    from libero_sim.recorder import record_libero
    from pipeline.datasets import embedded_root

    shift = resolve_shift(camera, "--camera-randomization")
    where = placement_choices.resolve(placements, placement_radius, "--placements")
    root = out or embedded_root("libero")
    if is_lerobot_dataset(root):
        click.echo(f"dataset already recorded at {root}; delete it to record again", err=True)
    else:
        if episodes_per_task is not None and tasks is None:
            raise click.UsageError("--episodes-per-task needs --tasks")
        record_libero(
            root,
            episodes=episodes,
            suites=tuple(suites.split(",")),
            max_steps=max_steps,
            seed=seed,
            progress=not quiet,
            tasks=recording_plan.parse_tasks(tasks) if tasks is not None else None,
            episodes_per_task=1 if episodes_per_task is None else episodes_per_task,
            placements=where,
            keep=keep,
            workers=workers,
            camera=shift,
        )
    click.echo(str(root))


@main.command("replay-libero")
@click.argument("demos", nargs=-1, required=True, type=click.Path(path_type=Path), metavar="HDF5_OR_FOLDER...")
@click.option("--out", "out", type=click.Path(path_type=Path), required=True, help="Dataset folder to create (must not exist).")
@click.option(
    "--size", type=click.IntRange(min=16), default=recording_plan.SIZE, show_default=True, help="Rendered image size in pixels (square)."
)
@click.option("--quiet", is_flag=True, help="No progress bars.")
@exit_on_user_error
def replay_libero_cmd(demos: tuple[Path, ...], out: Path, size: int, quiet: bool) -> None:
    """Render LIBERO's HDF5 demonstrations (files, or folders of *.hdf5) into a new LeRobot v3 dataset
    with depth and calibration; prints its path last."""
    from cache_schemas.lerobot_dataset import info_path
    from libero_sim.replay import replay_libero_demos

    t0 = time.perf_counter()
    replay_libero_demos(demos, out, size=size, progress=not quiet)
    episodes = json.loads(info_path(out).read_text())["total_episodes"]
    click.echo(f"replayed {episodes} demonstrations in {time.perf_counter() - t0:.1f} s", err=True)
    click.echo(str(out))


@main.command("libero-calibration")
@click.option(
    "--out",
    "out",
    type=click.Path(path_type=Path),
    default=None,
    help="Table file to write (default: the built-in table the libero profiles read).",
)
@click.option(
    "--tasks", default=None, help="Comma-separated SUITE:TASK_ID (default: every task of libero_spatial, _object, _goal, _10 and _90)."
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
@exit_on_user_error
def libero_calibration_cmd(out: Path | None, tasks: str | None, quiet: bool) -> None:
    """Generate LIBERO's calibration table from the simulator: agentview K and pose per task, wrist hand-eye."""
    from cache_schemas.profiles import builtin_table_path
    from libero_sim.calibration_tables import TABLE_NAME, generate_table, write_table
    from libero_sim.simulator import PACKAGED_SUITES, num_tasks

    chosen = None
    if tasks:
        try:
            chosen = [(suite, int(task_id)) for suite, task_id in (t.split(":") for t in tasks.split(","))]
        except ValueError:
            raise click.BadParameter(f"expected SUITE:TASK_ID,..., got {tasks!r}", param_hint="--tasks") from None
        unknown = [f"{s}:{t}" for s, t in chosen if s not in PACKAGED_SUITES or not 0 <= t < num_tasks(s)]
        if unknown:
            raise click.BadParameter(f"no such LIBERO task: {', '.join(unknown)}", param_hint="--tasks")
    click.echo(str(write_table(generate_table(chosen, progress=not quiet), out or builtin_table_path(TABLE_NAME))))


def _teacher_options(command):
    """The flags every registered teacher declares (teacher/registry.py), added to `build`."""
    from teacher.registry import all_options

    kinds = {
        "flag": {"is_flag": True},
        "path": {"type": click.Path(path_type=Path)},
        "checkpoint": {"type": str, "metavar": "PATH|hf://REPO[@REV]"},
        "int": {"type": int, "show_default": True},
        "str": {},
    }
    for option in reversed(all_options()):
        extra = kinds.get(option.kind) or {"type": click.Choice(list(option.choices)), "show_default": True}
        command = click.option(option.flag, option.name, default=option.default, help=option.help, **extra)(command)
    return command


def _teacher_help() -> str:
    from teacher.registry import TEACHERS

    return "Teacher: " + "; ".join(f"{p.name}: {p.description}" for p in TEACHERS.values()) + "."


@main.command()
@click.option("--dataset", required=True, help="'libero' (the embedded recording) or a LeRobot v3 dataset folder.")
@click.option("--teacher", default="sim_depth", show_default=True, help=_teacher_help())
@_teacher_options
@click.option("--out", "out", type=click.Path(path_type=Path), required=True, help="Cache folder to create or resume.")
@click.option(
    "--profile",
    "profile_file",
    default=None,
    help="Dataset profile: a built-in name (libero_hub, libero_openpi) or a JSON file (cameras, transforms, calibration).",
)
@click.option("--cameras", default=None, help="Comma-separated camera names (default: all in the profile).")
@click.option(
    "--output-transform",
    default="none",
    show_default=True,
    type=click.Choice(["none", "flip_x", "flip_y", "rot180"]),
    help="Extra transform of the cache images, to match an existing policy's convention.",
)
@click.option(
    "--shard-size",
    type=click.IntRange(min=1),
    default=64,
    show_default=True,
    help="Frames per shard (the unit of work, resume and repair).",
)
@click.option("--no-rgb", is_flag=True, help="Do not store the frames the teacher saw.")
@click.option("--device", default="cpu", show_default=True)
@click.option(
    "--batch-size",
    default=None,
    type=click.IntRange(min=1),
    help="Teacher batch size in view-frames (default: the largest that fits a GPU, found by probing; 16 on the CPU).",
)
@click.option(
    "--executor",
    default="local",
    type=click.Choice(["serial", "local", "ray"]),
    show_default=True,
    help=(
        "serial: every step in this process, one shard at a time (for debugging); "
        "local: stage processes on this machine; ray: a Ray cluster."
    ),
)
@click.option("--address", default=None, help="Ray cluster address (auto or HOST:PORT); default starts a local instance.")
@click.option(
    "--workers",
    default=None,
    type=click.IntRange(min=1),
    help="CPU worker processes (local; default one per core) or Ray workers (default: one per GPU, else one per CPU).",
)
@click.option("--num-gpus-per-worker", default=0.0, show_default=True, type=FiniteFloatRange(min=0))
@click.option("--repair", is_flag=True, help="First verify the cache and rebuild its damaged shards (g3vla-cache verify).")
@click.option("--quiet", is_flag=True, help="No progress bars.")
@exit_on_user_error
def build(
    dataset: str,
    teacher: str,
    out: Path,
    profile_file: str | None,
    cameras: str | None,
    output_transform: str,
    shard_size: int,
    no_rgb: bool,
    device: str,
    batch_size: int | None,
    executor: str,
    address: str | None,
    workers: int | None,
    num_gpus_per_worker: float,
    repair: bool,
    quiet: bool,
    **teacher_options,
) -> None:
    """Build (or resume) a teacher cache; prints a short audit, then the cache path last."""
    from cache_schemas.format import open_cache
    from diagnostics.audit import audit_cache, format_report
    from pipeline.build import BuildConfig
    from pipeline.datasets import resolve_dataset
    from pipeline.executors import make_executor
    from teacher.base import BuildTarget
    from teacher.registry import TeacherSpec

    root, profile = resolve_dataset(dataset, profile_file, cameras.split(",") if cameras else None)
    # The executor builds the teacher with the batch size it chooses (--batch-size, or probed).
    spec = TeacherSpec(teacher, teacher_options, BuildTarget(device=device))
    config = BuildConfig(
        dataset_root=root,
        profile=profile,
        out=out,
        teacher=spec,
        output_transform=output_transform,
        shard_size=shard_size,
        with_rgb=not no_rgb,
    )
    runner = make_executor(
        executor,
        config,
        workers=workers,
        batch_size=batch_size,
        progress=not quiet,
        address=address,
        num_gpus_per_worker=num_gpus_per_worker,
        repair=repair,
    )
    report = runner.build()
    if report.frames:
        click.echo(report.summary(), err=True)
    click.echo(format_report(audit_cache(open_cache(out))), err=True)
    click.echo(str(out))


@main.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--tau", default=None, type=float, help="Gate threshold (default: the cache's).")
@click.option("--max-frames", type=click.IntRange(min=1), default=256, show_default=True, help="Frames sampled for statistics.")
@exit_on_user_error
def audit(path: Path, as_json: bool, tau: float | None, max_frames: int) -> None:
    """What a cache holds, and how trustworthy it is."""
    from cache_schemas.format import open_cache
    from diagnostics.audit import audit_cache, format_report

    report = audit_cache(open_cache(path, require_complete=False), tau=tau, max_frames=max_frames)
    click.echo(json.dumps(report, indent=2) if as_json else format_report(report))


@main.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--workers", default=None, type=click.IntRange(min=1), help="Shards checked at once (default: one per CPU).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@exit_on_user_error
def verify(path: Path, as_json: bool, workers: int | None, quiet: bool) -> None:
    """Read every chunk of every shard and check it; exit status 1 when a shard is damaged or not done."""
    from cache_schemas.errors import CacheError
    from diagnostics.verify import format_verify, is_sound, verify_cache

    report = verify_cache(path, workers=workers, progress=not quiet)
    click.echo(json.dumps(report, indent=2) if as_json else format_verify(report))
    if not is_sound(report):
        damaged = ", ".join(report["damaged"]) or "none"
        raise CacheError(
            f"cache {report['path']} is not sound: damaged shards {damaged}; {len(report['not_done'])} shards not done; "
            f"repair with: {report['repair']}"
        )


@main.command()
@click.argument("caches", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "--out", "out", type=click.Path(path_type=Path), required=True, help="Report folder: teachers.json, a table per camera, PNG plots."
)
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option(
    "--frame",
    default=None,
    type=click.IntRange(min=0),
    help="Global index of the frame to plot (default: the worst; with several teachers, the middle one).",
)
@click.option(
    "--max-frames", default=None, type=click.IntRange(min=1), help="Compare this many frames spread over the cache (default: all)."
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
@exit_on_user_error
def compare(caches: tuple[Path, ...], out: Path, as_json: bool, frame: int | None, max_frames: int | None, quiet: bool) -> None:
    """Teacher caches against ground truth: CACHES are TEACHER_CACHE... GT_CACHE (the last is the
    ground truth). A table per camera (SI log error, AbsRel and delta<1.25 after median scaling,
    gate rate, cross-view agreement, frames/s) and every teacher on one frame; with one teacher,
    also median-depth log-ratios, scale-invariant error in MADs and its plots."""
    from cache_schemas.errors import CacheError
    from cache_schemas.format import open_cache
    from diagnostics.compare import compare_caches, format_comparison
    from diagnostics.teacher_table import compare_teachers, format_teachers

    if len(caches) < 2:
        raise CacheError("compare needs TEACHER_CACHE... GT_CACHE: at least one teacher cache, then the ground-truth cache")
    *teachers, gt = (open_cache(p) for p in caches)
    table = compare_teachers(teachers, gt, frame=frame, out_dir=out, max_frames=max_frames, progress=not quiet)
    detail = (
        compare_caches(teachers[0], gt, frame=frame, out_dir=out, max_frames=max_frames, progress=not quiet) if len(teachers) == 1 else None
    )
    if as_json:
        click.echo(json.dumps({"teachers": table, "detail": detail}, indent=2))
    else:
        click.echo("\n\n".join(text for text in (format_comparison(detail) if detail else None, format_teachers(table)) if text))


@main.command()
@click.argument("teacher_cache", type=click.Path(path_type=Path))
@click.option("--to", "gt_cache", type=click.Path(path_type=Path), required=True, help="Ground-truth cache of the same dataset.")
@click.option("--out", "out", type=click.Path(path_type=Path), required=True, help="Aligned cache folder to create (must not exist).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@exit_on_user_error
def align(teacher_cache: Path, gt_cache: Path, out: Path, quiet: bool) -> None:
    """A diagnostic copy of a teacher cache, its log z shifted per frame and camera to the ground truth's median depth."""
    from cache_schemas.format import open_cache
    from diagnostics.align import align_cache

    click.echo(str(align_cache(open_cache(teacher_cache), open_cache(gt_cache), out, progress=not quiet)))


if __name__ == "__main__":
    main()

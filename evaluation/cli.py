"""`g3vla-eval`: LIBERO rollouts against a policy server, their report, and two policies compared.

    g3vla-eval libero --server ws://127.0.0.1:8000 --suites libero_spatial,libero_object,libero_goal,libero_10
                      [--tasks 0,3] [--trials-per-task 50] [--seed 7] [--clients 4 | --executor ray [--address auto]]
                      [--videos-per-task 2] [--camera-shift none,small,large|SPEC.json]
                      [--withhold none,wrist,agentview,images [--withhold-trials-per-task 20]]
                      [--placements benchmark|fresh|wide|RINGS.json [--placement-radius 0.06]] [--out DIR]
    g3vla-eval report DIR[,DIR...] [--json] [--figure PATH]
    g3vla-eval compare A[,A...] B[,B...] [--json] [--figure PATH] [--twins-only] [--a-withheld CAMERAS] [--b-withheld CAMERAS]

Several folders a side are one policy's training seeds, pooled (folder s of A pairs with folder s of B).

Every user-facing failure is a one-line `error: ...` on stderr and exit status 1.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import click

from cache_schemas.errors import FiniteFloatRange, OneLineGroup, exit_on_user_error
from evaluation import protocol
from libero_sim.placements import EVALUATION_CHOICES, EVALUATION_DEFAULT, RADIUS_OPTION


@click.group(cls=OneLineGroup)
def main() -> None:
    """LIBERO evaluation of a policy served over the websocket protocol."""


def _ints(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise protocol.EvaluationError(f"--tasks takes task ids like 0,3; got {text!r}") from None


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


@main.command()
@click.option("--server", default="ws://127.0.0.1:8000", show_default=True, help="Policy server address.")
@click.option("--suites", default=",".join(protocol.SUITES), show_default=True)
@click.option("--tasks", default=None, help="Task ids of each suite, e.g. 0,3 (default: all).")
@click.option("--trials-per-task", default=protocol.TRIALS_PER_TASK, show_default=True, type=click.IntRange(1))
@click.option("--seed", default=protocol.SEED, show_default=True)
@click.option("--clients", default=1, show_default=True, type=click.IntRange(1), help="Client processes on this machine.")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True)
@click.option("--address", default=None, help="Ray cluster address (e.g. auto); default: a local Ray instance.")
@click.option("--videos-per-task", default=2, show_default=True, type=click.IntRange(0), help="MP4s of the first N trials of each task.")
@click.option(
    "--out", type=click.Path(path_type=Path), default=Path("runs/eval"), show_default=True, help="Results folder (a rerun resumes it)."
)
@click.option(
    "--max-steps", default=None, type=click.IntRange(1), help="Override every suite's step limit (smoke tests; not the protocol)."
)
@click.option(
    "--camera-shift",
    "camera_shifts",
    default="none",
    show_default=True,
    metavar="LEVEL|SPEC.json,...",
    help="Move the agentview camera at each trial's reset: levels none, small, medium, large, or JSON files of bands; each is run.",
)
@click.option(
    "--withhold",
    default="none",
    show_default=True,
    metavar="none|images|CAMERA[+CAMERA],...",
    help="Send these cameras as mid-grey images (true K and pose): none, images (every camera), wrist, agentview; each is run.",
)
@click.option(
    "--withhold-trials-per-task",
    type=click.IntRange(min=1),
    default=None,
    help="Trials per task under each withholding: the first N of --trials-per-task, each paired with its twin seen whole "
    "[default: --trials-per-task].",
)
@click.option(
    "--placements",
    default=EVALUATION_DEFAULT,
    show_default=True,
    metavar="|".join((*EVALUATION_CHOICES, "RINGS.json")),
    help="Where the objects start: trial k's packaged init state k, or trial k's own seeded placement by the env's reset (fresh), "
    "within --placement-radius of each region's centre with any yaw (wide), or in a JSON file's rings.",
)
@click.option("--placement-radius", **RADIUS_OPTION)
@click.option(
    "--api-key", default=lambda: os.environ.get("G3VLA_API_KEY"), help="Sent as 'Authorization: Api-Key KEY' [env G3VLA_API_KEY]."
)
@click.option(
    "--connect-timeout",
    default=120.0,
    show_default=True,
    type=FiniteFloatRange(0, 86400),
    help="Seconds a client waits for the server to accept a connection (at a trial's start, or after one dropped: "
    "the trial then runs again from its start); past it the run stops.",
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
@exit_on_user_error
def libero(
    server,
    suites,
    tasks,
    trials_per_task,
    seed,
    clients,
    executor,
    address,
    videos_per_task,
    out,
    max_steps,
    camera_shifts,
    withhold,
    withhold_trials_per_task,
    placements,
    placement_radius,
    api_key,
    connect_timeout,
    quiet,
) -> None:
    """Run the LIBERO protocol's trials against a policy server; print the table."""
    from evaluation import report
    from evaluation.run import run_trials
    from evaluation.withhold import parse_conditions
    from libero_sim import placements as placement_choices
    from libero_sim.camera_shift import check_on_scenes, resolve_shifts

    # SIGTERM unwinds like Ctrl-C, so client processes are stopped and the results file closed.
    signal.signal(signal.SIGTERM, _interrupt)
    shifts = resolve_shifts(camera_shifts, "--camera-shift")
    conditions = parse_conditions(withhold.split(","), "--withhold")
    placement = placement_choices.resolve(placements, placement_radius, "--placements", EVALUATION_CHOICES)
    specs = protocol.trial_specs(
        [s.strip() for s in suites.split(",") if s.strip()],
        _ints(tasks),
        trials_per_task,
        [s.name for s in shifts],
        conditions,
        placement.name,
        withhold_trials_per_task,
    )
    scenes = sorted({(s.suite, s.task_id) for s in specs})
    for shift in shifts:
        check_on_scenes(shift, scenes, "--camera-shift")
    placement_choices.check_on_tasks(placement, scenes, "--placements")
    summary = run_trials(
        specs,
        out,
        server=server,
        seed=seed,
        clients=clients,
        executor=executor,
        address=address,
        videos_per_task=videos_per_task,
        max_steps=max_steps,
        api_key=api_key,
        progress=not quiet,
        camera_shifts=shifts,
        connect_timeout_s=connect_timeout,
        placement=placement,
    )
    click.echo(report.format_table(summary))


def _folders(text: str) -> list[Path]:
    """FOLDER[,FOLDER...]: one evaluation folder per training seed."""
    folders = [Path(t.strip()) for t in text.split(",") if t.strip()]
    if not folders:
        raise protocol.EvaluationError(f"no evaluation folder in {text!r}")
    return folders


@main.command("report")
@click.argument("out", metavar="DIR[,DIR...]")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@click.option(
    "--figure",
    type=click.Path(path_type=Path),
    default=None,
    help="The PNG to write [default: DIR/report.png; with several seeds' folders, the first's report-seeds.png].",
)
@exit_on_user_error
def report_cmd(out: str, as_json: bool, figure: Path | None) -> None:
    """Successes / trials, rate and 95% Wilson interval per task, per suite and macro; several
    folders (one per training seed) pooled, with each seed's rate and their spread."""
    from evaluation import report

    folders = _folders(out)
    summary = report.load_summary(*folders)
    figure = figure or folders[0] / ("report.png" if len(folders) == 1 else "report-seeds.png")
    figure.parent.mkdir(parents=True, exist_ok=True)
    report.plot(summary, figure)
    click.echo(json.dumps(summary, indent=2) if as_json else report.format_table(summary))


@main.command("compare")
@click.argument("folder_a", metavar="A[,A...]")
@click.argument("folder_b", metavar="B[,B...]")
@click.option("--json", "as_json", is_flag=True, help="Print the comparison as JSON.")
@click.option(
    "--figure", type=click.Path(path_type=Path), default=None, help="The PNG to write [default: A/compare-<B's folder name>.png]."
)
@click.option("--twins-only", is_flag=True, help="Only the trials with a twin on the other side, so both rates cover the same trials.")
@click.option(
    "--a-withheld",
    default=None,
    metavar="none|images|CAMERA[+CAMERA]",
    help="Only A's trials with these cameras withheld, paired across withholdings (B's default: none withheld).",
)
@click.option(
    "--b-withheld",
    default=None,
    metavar="none|images|CAMERA[+CAMERA]",
    help="Only B's trials with these cameras withheld, paired across withholdings (A's default: none withheld).",
)
@exit_on_user_error
def compare_cmd(
    folder_a: str, folder_b: str, as_json: bool, figure: Path | None, twins_only: bool, a_withheld: str | None, b_withheld: str | None
) -> None:
    """Policy A against policy B from their result folders: A - B over the trials both ran alike (paired) and over all (unpaired)."""
    from evaluation import compare
    from evaluation.withhold import parse_condition

    folders_a, folders_b = _folders(folder_a), _folders(folder_b)
    withheld = [
        None if text is None else parse_condition(text, flag) for text, flag in ((a_withheld, "--a-withheld"), (b_withheld, "--b-withheld"))
    ]
    summary = compare.compare(folders_a, folders_b, twins_only, *withheld)
    figure = figure or folders_a[0] / f"compare-{folders_b[0].resolve().name}.png"
    figure.parent.mkdir(parents=True, exist_ok=True)
    compare.plot(summary, figure)
    click.echo(json.dumps(summary, indent=2) if as_json else compare.format_table(summary))


if __name__ == "__main__":
    main()

"""`g3vla-experiment`: run an experiment spec, or report an experiment folder.

    g3vla-experiment run SPEC.json --out DIR [--variants full,baseline,...] [--tasks SUITE:ID,...]
                         [--trials-per-task N] [--seeds N | --seed K ...] [--executor local|ray [--address auto]] [--num-gpus G]
                         [--parallel] [--quiet] [--publish RECORDS]
    g3vla-experiment report DIR [--json]
    g3vla-experiment publish DIR [--records experiments/results]
    g3vla-experiment results RECORDS [--out docs/results.md] [--specs DIR]

Every user error is one `error: ...` line and exit status 1, found before any step runs.
"""

from __future__ import annotations

import contextlib
import json
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import click

from cache_schemas.errors import G3VLAError, OneLineGroup, exit_on_user_error


@click.group(cls=OneLineGroup)
def main() -> None:
    """The paper's ablation as one command: recording, caches, a training run per variant and seed, evaluations, results."""


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


@main.command()
@click.argument("spec_file", type=click.Path(path_type=Path), metavar="SPEC.json")
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    required=True,
    help="Experiment folder (a rerun resumes it; new variants and seeds add to it).",
)
@click.option("--variants", default=None, help="Comma-separated variants to run (default: the spec's).")
@click.option("--tasks", default=None, metavar="SUITE:ID,...", help="Tasks to record and evaluate (default: the spec's).")
@click.option("--trials-per-task", type=int, default=None, help="Evaluation trials per task (default: the spec's).")
@click.option("--seeds", type=int, default=None, help="Seeds 0..N-1 of every variant (default: the spec's).")
@click.option(
    "--seed",
    "seed_list",
    type=int,
    multiple=True,
    help="Only seed K of every variant (repeatable), in place of --seeds: e.g. the seeds a lost folder still lacks.",
)
@click.option(
    "--executor",
    type=click.Choice(["local", "ray"]),
    default="local",
    show_default=True,
    help="local: this machine; ray: cache build, training runs and evaluation trials on a Ray cluster.",
)
@click.option("--address", default=None, help="Ray cluster address (auto or HOST:PORT); default starts a local instance.")
@click.option("--num-gpus", type=float, default=0.0, show_default=True, help="GPUs per training run under --executor ray.")
@click.option(
    "--parallel", is_flag=True, help="Run steps side by side (an evaluation while the next variant trains) on a machine with few cores too."
)
@click.option("--quiet", is_flag=True, help="No progress bars inside the steps (the step lines stay).")
@click.option(
    "--publish",
    "records",
    type=click.Path(path_type=Path, file_okay=False),
    default=None,
    help="As each evaluation finishes, copy the finished records into this folder, as `publish` does (e.g. experiments/results).",
)
@exit_on_user_error
def run(
    spec_file: Path,
    out: Path,
    variants: str | None,
    tasks: str | None,
    trials_per_task: int | None,
    seeds: int | None,
    seed_list: tuple[int, ...],
    executor: str,
    address: str | None,
    num_gpus: float,
    parallel: bool,
    quiet: bool,
    records: Path | None,
) -> None:
    """Run (or resume) every step of the experiment, then write DIR/results.md, results.json and ablation.png."""
    from experiment.context import Context
    from experiment.index import write_index
    from experiment.plan import plan_experiment
    from experiment.report import RESULTS_MD, write_report
    from experiment.scheduler import run_plan, side_by_side
    from experiment.spec import load_spec, with_overrides

    # SIGTERM unwinds like Ctrl-C: the step in progress stops its server and client processes.
    signal.signal(signal.SIGTERM, _interrupt)
    if seeds is not None and seed_list:
        raise G3VLAError("give --seeds N or --seed K, not both")
    out, records = out.resolve(), records and records.resolve()
    chosen_seeds = seed_list or seeds
    spec = with_overrides(load_spec(spec_file), variants=variants, tasks=tasks, trials_per_task=trials_per_task, seeds=chosen_seeds)
    plan = plan_experiment(spec, out)
    out.mkdir(parents=True, exist_ok=True)
    write_index(plan, out)
    try:
        with _ray(executor, address):
            run_plan(
                Context(out, plan, progress=not quiet, executor=executor, address=address, num_gpus=num_gpus, records=records),
                side_by_side(parallel, executor),
            )
    except KeyboardInterrupt:
        click.echo("interrupted; the same command resumes it (finished steps are kept)", err=True)
        raise SystemExit(130) from None
    write_report(out)
    click.echo(f"results: {out / RESULTS_MD}", err=True)
    click.echo(str(out))


@contextlib.contextmanager
def _ray(executor: str, address: str | None) -> Iterator[Any]:
    """One Ray session for the whole run (the steps' own sessions join it)."""
    if executor != "ray":
        yield None
        return
    from runtime.ray_session import ray_session

    with ray_session(address) as ray:
        yield ray


@main.command("report")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print results.json instead of results.md.")
@exit_on_user_error
def report_cmd(out: Path, as_json: bool) -> None:
    """Write OUT/results.md, results.json and the figures from the experiment folder, and print them."""
    from experiment.report import format_markdown, write_report

    summary = write_report(out)
    click.echo(json.dumps(summary, indent=2) if as_json else format_markdown(summary))


@main.command("publish")
@click.argument("out", type=click.Path(path_type=Path, file_okay=False, exists=True), metavar="DIR")
@click.option(
    "--records",
    type=click.Path(path_type=Path, file_okay=False),
    default=Path("experiments/results"),
    show_default=True,
    help="The committed records folder; DIR's records go into RECORDS/<experiment>/<variant>-seed<k>/.",
)
@exit_on_user_error
def publish_cmd(out: Path, records: Path) -> None:
    """Copy each finished evaluation's trial records and its training's metrics from the experiment folder DIR into RECORDS,
    and print the folders that changed."""
    from experiment.publish import publish

    for folder in publish(out, records):
        click.echo(str(folder))


@main.command("results")
@click.argument("records", type=click.Path(path_type=Path, file_okay=False, exists=True), metavar="RECORDS")
@click.option(
    "--out",
    type=click.Path(path_type=Path, dir_okay=False),
    default=Path("docs/results.md"),
    show_default=True,
    help="The document; its figures go into the folder of the same name without the suffix.",
)
@click.option(
    "--specs",
    type=click.Path(path_type=Path, file_okay=False, exists=True),
    default=None,
    help="Folder of the experiment specs, <experiment>.json [default: RECORDS' parent].",
)
@exit_on_user_error
def results_cmd(records: Path, out: Path, specs: Path | None) -> None:
    """Write the results document and its figures from committed trial records: RECORDS/<experiment>/<variant>-seed<k>/results.jsonl."""
    from experiment.results_document import write_document

    write_document(records, out, specs)
    click.echo(str(out))


if __name__ == "__main__":
    main()

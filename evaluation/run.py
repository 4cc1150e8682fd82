"""A run of LIBERO trials against a policy server, the code path of `g3vla-eval libero`: check the
server, record the run's settings (a rerun with other settings is refused), skip the trials already
in `<out>/results.jsonl`, run the rest on the chosen executor, then summarise and plot."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evaluation import protocol
from evaluation.protocol import TrialSpec
from libero_sim.camera_shift import NamedShift
from libero_sim.placements import BENCHMARK, NamedPlacement


def server_metadata(server: str, api_key: str | None, connect_timeout_s: float = 120.0) -> dict:
    """The server's metadata, checked: it serves the cameras and the action size LIBERO needs."""
    from evaluation.observation import server_cameras
    from libero_sim import simulator
    from serving.client import PolicyClient, PolicyServerError

    try:
        with PolicyClient(server, api_key, connect_timeout_s=connect_timeout_s) as client:
            metadata = client.metadata
    except PolicyServerError as exc:
        raise protocol.EvaluationError(str(exc)) from None
    server_cameras(metadata)
    if metadata.get("action_dim", simulator.ACTION_DIM) != simulator.ACTION_DIM:
        raise protocol.EvaluationError(f"the policy's action_dim is {metadata.get('action_dim')}; LIBERO takes {simulator.ACTION_DIM}")
    return metadata


def run_trials(
    specs: list[TrialSpec],
    out: Path,
    *,
    server: str,
    seed: int = protocol.SEED,
    clients: int = 1,
    executor: str = "local",
    address: str | None = None,
    videos_per_task: int = 2,
    max_steps: int | None = None,
    api_key: str | None = None,
    progress: bool = True,
    camera_shifts: Sequence[NamedShift] = (),
    connect_timeout_s: float = 120.0,
    placement: NamedPlacement = NamedPlacement(BENCHMARK),
) -> dict[str, Any]:
    """Run the trials of `specs` not yet in `out` against `server` and return the run's summary
    (evaluation.report.summarize); writes `out/report.png`. `camera_shifts` defines the shifts
    the specs name that are not levels; `placement` is where every trial's objects start (a folder
    holds one: its run.json says which, so a report never pools two)."""
    from tqdm.auto import tqdm

    from evaluation import executors, report
    from evaluation.results import ResultsLog, check_camera_shifts, check_run, pending
    from evaluation.trial import EvalRunConfig
    from evaluation.withhold import check_against_server

    metadata = server_metadata(server, api_key, connect_timeout_s)
    check_against_server({s.withhold for s in specs}, metadata["cameras"])
    # Placements as None for the init states: what a run.json written before placements reads as.
    # A run.json without policy_noise was written when every request drew fresh noise, unseeded:
    # its folder is not resumed with seeded trials.
    check_run(
        out,
        {
            "seed": seed,
            "policy_noise": "seeded",
            "max_steps_override": max_steps,
            "policy": json.loads(json.dumps(metadata, default=str)),
            "placements": None if placement.name == BENCHMARK else placement.as_dict(),
        },
    )
    check_camera_shifts(out, {s.name: s.as_dict() for s in camera_shifts})
    todo = pending(specs, out)
    print(f"{len(specs) - len(todo)} of {len(specs)} trials already in {out}; running {len(todo)}", file=sys.stderr)
    config = EvalRunConfig(
        server=server,
        out=str(out),
        seed=seed,
        max_steps_override=max_steps,
        videos_per_task=videos_per_task,
        api_key=api_key,
        camera_shifts={s.name: s.shift for s in camera_shifts},
        connect_timeout_s=connect_timeout_s,
        placement=placement,
    )
    bar = tqdm(total=len(todo), desc="trials", unit="trial", disable=not progress)
    wins = [0, 0]
    with ResultsLog(out) as log:

        def on_result(record: dict) -> None:
            log.append(record)
            wins[0] += bool(record["success"])
            wins[1] += 1
            bar.set_postfix(success=f"{wins[0]}/{wins[1]} ({wins[0] / wins[1]:.0%})")
            bar.update()

        try:
            if executor == "ray":
                executors.run_ray(todo, config, on_result, address)
            elif clients == 1:
                executors.run_in_process(todo, config, on_result)
            else:
                executors.run_client_processes(todo, config, clients, on_result)
        finally:
            bar.close()
    summary = report.load_summary(out)
    report.plot(summary, Path(out) / "report.png")
    return summary

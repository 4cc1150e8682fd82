"""The evaluation step: serve the run's policy (its end, or a checkpoint's policy file) with
`g3vla-serve` on a free port, run `g3vla-eval libero`'s code path against it (evaluation/run.py)
with the step's folder as the results folder, so `g3vla-eval report STEP_DIR` reads it and a rerun
resumes its trials; the server is stopped however the step ends."""

from __future__ import annotations

import secrets
from collections.abc import Sequence

from experiment.context import Context
from experiment.server import policy_server
from experiment.step_inputs import EvalInputs, EvalOptions, Task
from experiment.steps import ExperimentStep
from experiment.training import checkpoint_policy_path
from libero_sim.placements import BENCHMARK

SERVER_LOG = "server.log"


def eval_step(step: ExperimentStep, ctx: Context) -> None:
    from evaluation.run import run_trials
    from libero_sim.camera_shift import NamedShift
    from libero_sim.placements import NamedPlacement
    from trainer.policy_file import POLICY_FILE

    i: EvalInputs = step.inputs
    options: EvalOptions = step.options
    run = ctx.folder(i.train)
    policy = run / POLICY_FILE if i.checkpoint is None else checkpoint_policy_path(run, i.checkpoint)
    out = ctx.folder(step.key)
    shifts = [NamedShift.from_dict(s) for s in i.camera_shifts or ()]
    placement = NamedPlacement(BENCHMARK) if i.placements is None else NamedPlacement.from_dict(i.placements)
    host, api_key = server_address(ctx)
    with policy_server(policy, out / SERVER_LOG, host=host, device=i.device, api_key=api_key) as url:
        specs = trial_specs(
            i.tasks,
            i.trials_per_task,
            [s.name for s in shifts] or ["none"],
            [(), *(i.withhold or ())],
            placement.name,
            i.withhold_trials_per_task,
        )
        run_trials(
            specs,
            out,
            server=url,
            seed=i.seed,
            clients=options.clients,
            executor=ctx.executor,
            address=ctx.address,
            videos_per_task=i.videos_per_task,
            max_steps=i.max_steps,
            api_key=api_key,
            progress=ctx.progress,
            camera_shifts=shifts,
            placement=placement,
        )


def trial_specs(
    tasks: Sequence[Task],
    trials_per_task: int,
    camera_shifts: list[str],
    withhold: list[tuple[str, ...]],
    placements: str = BENCHMARK,
    withheld_trials_per_task: int | None = None,
) -> list:
    """The trials of `tasks` ((suite, id) pairs, any suites) at each camera shift under each
    withholding (() withholds nothing; the others run the first `withheld_trials_per_task`), from
    `placements`, in the protocol's order per task."""
    from evaluation.protocol import trial_specs as protocol_specs

    return [
        spec
        for suite, task_id in tasks
        for spec in protocol_specs([suite], [task_id], trials_per_task, camera_shifts, withhold, placements, withheld_trials_per_task)
    ]


def server_address(ctx: Context) -> tuple[str, str | None]:
    """Where the server listens: 127.0.0.1 for clients on this machine; for Ray clients on other
    machines of a cluster, this node's address, behind a one-off API key."""
    if ctx.executor != "ray" or ctx.address is None:
        return "127.0.0.1", None
    return ctx.ray().util.get_node_ip_address(), secrets.token_hex(16)

"""LIBERO evaluation throughput, today's loop beside the loop before it rendered only what is read,
in one run: trials/min with 1 and 2 client processes against one policy server, where a step's time
goes (render, physics, observation, request, policy), the reset, and from those the wall time of
the full protocol (4 suites x 10 tasks x 50 trials) on N cores.

The previous loop (`--baseline`, emulated here in the same code) rendered both cameras' RGB and depth
at every env.step and rebuilt the model from XML at every reset; today's renders RGB, only on the
steps whose observation is sent (the last action of each executed chunk), and resets softly. Both
run the same trials and the same actions, so their outcomes are the same.

The server is a policy with negligible compute answering chunks of 8 (the client executes 5), so
the figures are the harness's own cost; a real policy adds its `policy` time per request. Trials
are cut to --steps policy steps; the full-protocol estimate scales the measured per-step and
per-trial costs to the protocol's step limits (every trial running to its limit, i.e. a policy that
never succeeds: the upper bound).

    python -m benchmarks.bench_eval [--steps 120] [--trials 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from benchmarks.report import write_json
from evaluation import executors, protocol
from evaluation.trial import EvalRunConfig
from libero_sim import simulator
from runtime.pool import TaskPool

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from support.fake_policy_server import FakeServer, KnownActions  # noqa: E402

SUITE, TASK = "libero_object", 0


def step_costs(steps: int) -> dict:
    """ms per env.step: both cameras RGB and depth (what LIBERO's env renders when asked for depth),
    both cameras RGB only, and no camera (physics and controller)."""
    from libero_sim.episode_start import EpisodeSpec, start_episode

    result = {}
    for name, depth in (("rgb_depth_ms", True), ("rgb_ms", False)):
        env = simulator.make_env(SUITE, TASK, protocol.IMAGE_SIZE, depth=depth, hard_reset=False)
        try:
            start_episode(env, EpisodeSpec(SUITE, TASK, 0), protocol.SEED)
            result[name] = 1000 * _mean_step(env, steps, render=True)
            if not depth:
                result["no_render_ms"] = 1000 * _mean_step(env, steps, render=False)
        finally:
            env.close()
    return result


def _mean_step(env, steps: int, render: bool) -> float:
    with simulator.rendering(env, on=render):
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(protocol.WAIT_ACTION)
        return (time.perf_counter() - t0) / steps


def reset_costs(repeats: int = 3) -> dict:
    """Seconds per trial start (reset, init state, the protocol's wait steps), hard as before, soft now."""
    from libero_sim.episode_start import EpisodeSpec, start_episode

    result = {}
    for name, hard, emulate in (("hard_s", True, True), ("soft_s", False, False)):
        env = simulator.make_env(SUITE, TASK, protocol.IMAGE_SIZE, depth=hard, hard_reset=hard)
        try:
            with previous_loop() if emulate else contextlib.nullcontext():
                start_episode(env, EpisodeSpec(SUITE, TASK, 0), protocol.SEED)  # warm
                t0 = time.perf_counter()
                for k in range(repeats):
                    start_episode(env, EpisodeSpec(SUITE, TASK, k), protocol.SEED)
                result[name] = (time.perf_counter() - t0) / repeats
        finally:
            env.close()
    return result


@contextlib.contextmanager
def previous_loop() -> Iterator[None]:
    """The loop as it was: every env made with depth and hard resets, every step rendering."""
    make_env, rendering = simulator.make_env, simulator.rendering

    def old_make_env(suite: str, task_id: int, size: int = 256, **_: object):
        return make_env(suite, task_id, size)  # depth=True, hard_reset=True: the defaults

    @contextlib.contextmanager
    def always(env, on: bool) -> Iterator[None]:
        yield

    simulator.make_env, simulator.rendering = old_make_env, always
    try:
        yield
    finally:
        simulator.make_env, simulator.rendering = make_env, rendering


class _PreviousLoopHandler(executors._TrialHandler):
    """A client process of the previous loop (the emulation lasts the process's life)."""

    def __init__(self, config: EvalRunConfig) -> None:
        self._previous = previous_loop()  # held: a dropped context manager would undo the emulation
        self._previous.__enter__()
        super().__init__(config)


def timed_run(clients: int, trials: int, steps: int, url: str, out: Path, baseline: bool) -> dict:
    specs = protocol.trial_specs([SUITE], [TASK], trials)
    config = EvalRunConfig(server=url, out=str(out), max_steps_override=steps)
    records: list[dict] = []
    t0 = time.perf_counter()
    if clients == 1:
        with previous_loop() if baseline else contextlib.nullcontext():
            executors.run_in_process(specs, config, records.append)
    else:
        handler = _PreviousLoopHandler if baseline else executors._TrialHandler
        pool = TaskPool(functools.partial(handler, config), clients, name="client", affinity=lambda spec: (spec.suite, spec.task_id))
        pool.run(specs, records.append, lambda spec, why: None)
    wall = time.perf_counter() - t0
    assert len(records) == len(specs) and not any(r["error"] for r in records), [r["error"] for r in records]
    return {"wall_s": wall, "records": records}


def summary(runs: list[dict]) -> dict:
    """Rates over the runs of one loop and client count (their trials pooled)."""
    records = [r for run in runs for r in run["records"]]
    wall = sum(run["wall_s"] for run in runs)
    timing = {k: float(np.sum([r["timing"][k] for r in records])) for k in ("reset", "env_step", "observation", "request", "policy")}
    policy_steps = sum(r["steps"] for r in records)
    return {
        "trials": len(records),
        "outcomes": sorted((r["trial"], r["success"], r["steps"]) for r in records),
        "wall_s": wall,
        "trials_per_min": 60 * len(records) / wall,
        "ms_per_policy_step": {k: 1000 * v / policy_steps for k, v in timing.items() if k != "reset"},
        "reset_s_per_trial": timing["reset"] / len(records),
        "trial_s_mean": float(np.mean([r["wall_s"] for r in records])),
    }


def compare_loops(clients: int, trials: int, steps: int, url: str, tmp: Path) -> dict:
    """The previous loop and today's on the same trials, in the order previous, now, now, previous,
    so a machine whose speed drifts during the run slows both alike."""
    runs: dict[str, list[dict]] = {"previous": [], "now": []}
    for i, name in enumerate(("previous", "now", "now", "previous")):
        runs[name].append(timed_run(clients, clients * trials, steps, url, tmp / f"{name}{clients}-{i}", name == "previous"))
    result = {name: summary(r) for name, r in runs.items()}
    assert result["now"]["outcomes"] == result["previous"]["outcomes"], "the two loops ran the same trials to different outcomes"
    result["trials_per_min_ratio_now_vs_previous"] = result["now"]["trials_per_min"] / result["previous"]["trials_per_min"]
    return result


def full_protocol_estimate(one: dict, cores: tuple[int, ...] = (2, 8, 32, 64)) -> dict:
    """Hours for 4 suites x 10 tasks x 50 trials, every trial to its step limit, one client per core."""
    per_step = sum(one["ms_per_policy_step"][k] for k in ("env_step", "observation", "request")) / 1000
    trials = 10 * protocol.TRIALS_PER_TASK
    serial = sum(trials * (one["reset_s_per_trial"] + protocol.MAX_STEPS[s] * per_step) for s in protocol.SUITES)
    return {"serial_hours": serial / 3600, **{f"hours_on_{n}_cores": serial / n / 3600 for n in cores}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=120, help="Policy steps per trial (cut short).")
    parser.add_argument("--trials", type=int, default=2, help="Trials per client in each of the four runs of a loop comparison.")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    result: dict = {"steps_per_trial": args.steps, "step": step_costs(20), "trial_start": reset_costs()}
    with FakeServer(KnownActions(horizon=8)) as server, tempfile.TemporaryDirectory() as tmp:
        for clients in (1, 2):
            result[f"clients_{clients}"] = compare_loops(clients, args.trials, args.steps, server.url, Path(tmp))
    result["trials_per_min_ratio_2_vs_1_clients"] = (
        result["clients_2"]["now"]["trials_per_min"] / result["clients_1"]["now"]["trials_per_min"]
    )
    result["loop_step_vs_rgb_step"] = result["clients_1"]["now"]["ms_per_policy_step"]["env_step"] / result["step"]["rgb_ms"]
    result["full_protocol"] = full_protocol_estimate(result["clients_1"]["now"])
    print(result)
    write_json(args.json, result)


if __name__ == "__main__":
    main()

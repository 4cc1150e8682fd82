"""LIBERO evaluation throughput: simulator steps/s per client and trials/min with 1 and 2 client
processes against one policy server (side by side in one run), where a step's time goes (render,
physics, observation, request, policy), and from those the wall time of the full protocol
(4 suites x 10 tasks x 50 trials) on N cores.

The server is a policy with negligible compute answering chunks of 8 (the client executes 5), so
the figures are the harness's own cost; a real policy adds its `policy` time per request. Trials
are cut to --steps policy steps to keep the run short; the full-protocol estimate scales the
measured per-step and per-trial costs to the protocol's step limits (every trial running to its
limit, i.e. a policy that never succeeds: the upper bound).

    python -m benchmarks.bench_eval [--steps 40] [--trials 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.report import write_json
from evaluation import executors, protocol
from evaluation.trial import RunConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from fake_policy_server import FakeServer, KnownActions  # noqa: E402

SUITE, TASK = "libero_object", 0


def render_vs_physics(steps: int) -> dict:
    """ms per env.step, and of it the two cameras' render (RGB + depth, as the env renders them)."""
    from libero_sim import simulator
    from libero_sim.recorder import EpisodeSpec, start_episode

    env = simulator.make_env(SUITE, TASK, protocol.IMAGE_SIZE)
    try:
        start_episode(env, EpisodeSpec(SUITE, TASK, 0), protocol.SEED)
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(protocol.WAIT_ACTION)
        step = (time.perf_counter() - t0) / steps
        t0 = time.perf_counter()
        for _ in range(steps):
            for camera in simulator.CAMERAS.values():
                env.sim.render(camera_name=camera, width=protocol.IMAGE_SIZE, height=protocol.IMAGE_SIZE, depth=True)
        render = (time.perf_counter() - t0) / steps
    finally:
        env.close()
    return {"step_ms": 1000 * step, "render_ms": 1000 * render, "physics_and_control_ms": 1000 * (step - render)}


def timed_run(clients: int, trials: int, steps: int, url: str, out: Path) -> dict:
    specs = protocol.trial_specs([SUITE], [TASK], trials)
    config = RunConfig(server=url, out=str(out), max_steps_override=steps)
    records: list[dict] = []
    t0 = time.perf_counter()
    if clients == 1:
        executors.run_in_process(specs, config, records.append)
    else:
        executors.run_client_processes(specs, config, clients, records.append)
    wall = time.perf_counter() - t0
    timing = {k: float(np.sum([r["timing"][k] for r in records])) for k in ("reset", "env_step", "observation", "request", "policy")}
    total_steps = sum(r["steps"] + protocol.WAIT_STEPS for r in records)
    return {
        "clients": clients,
        "trials": len(records),
        "wall_s": wall,
        "trials_per_min": 60 * len(records) / wall,
        "sim_steps_per_s_per_client": total_steps / timing["env_step"],
        "ms_per_policy_step": {k: 1000 * v / sum(r["steps"] for r in records) for k, v in timing.items() if k != "reset"},
        "reset_s_per_trial": timing["reset"] / len(records),
        "trial_s_mean": float(np.mean([r["wall_s"] for r in records])),
    }


def full_protocol_estimate(one: dict, cores: tuple[int, ...] = (2, 8, 32, 64)) -> dict:
    """Hours for 4 suites x 10 tasks x 50 trials, every trial to its step limit, one client per core."""
    per_step = sum(one["ms_per_policy_step"][k] for k in ("env_step", "observation", "request")) / 1000
    per_trial = one["reset_s_per_trial"] + protocol.WAIT_STEPS / one["sim_steps_per_s_per_client"]
    trials = 10 * protocol.TRIALS_PER_TASK
    serial = sum(trials * (per_trial + protocol.MAX_STEPS[s] * per_step) for s in protocol.SUITES)
    return {"serial_hours": serial / 3600, **{f"hours_on_{n}_cores": serial / n / 3600 for n in cores}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=40, help="Policy steps per trial (cut short).")
    parser.add_argument("--trials", type=int, default=2, help="Trials per client.")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    result: dict = {"steps_per_trial": args.steps, "render_vs_physics": render_vs_physics(20)}
    with FakeServer(KnownActions(horizon=8)) as server, tempfile.TemporaryDirectory() as tmp:
        result["one_client"] = timed_run(1, args.trials, args.steps, server.url, Path(tmp) / "c1")
        result["two_clients"] = timed_run(2, 2 * args.trials, args.steps, server.url, Path(tmp) / "c2")
    result["trials_per_min_ratio_2_vs_1"] = result["two_clients"]["trials_per_min"] / result["one_client"]["trials_per_min"]
    result["full_protocol"] = full_protocol_estimate(result["one_client"])
    print(result)
    write_json(args.json, result)


if __name__ == "__main__":
    main()

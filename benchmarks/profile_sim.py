"""Where the simulator loop's time goes: cProfile of evaluation trials and of recorded episodes,
summed into named parts (each row a function's cumulative time, so a row includes the rows indented
under it), as the tables in docs/benchmarks.md.

    python -m benchmarks.profile_sim eval [--steps 120] [--trials 2]
    python -m benchmarks.profile_sim record [--episodes 2]

The evaluation trials run in this process against a policy with negligible compute answering
chunks of 8 (the client executes 5); the recorded episodes are libero_object task 0 at fresh
placements, written as the recorder writes them (LeRobot encodes at the end of each episode). The
first trial or episode only warms up (builds the env) and is not profiled.
"""

from __future__ import annotations

import argparse
import cProfile
import importlib
import inspect
import pstats
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

# (indent, label, "module:function") rows of each table.
EVAL_PARTS = [
    (0, "trial start (soft reset, init state, 10 wait steps)", "evaluation.trial:start_trial"),
    (0, "env.step (policy steps and wait steps)", "robosuite.environments.base:MujocoEnv.step"),
    (1, "physics (MjSim.step: MuJoCo substeps)", "robosuite.utils.binding_utils:MjSim.step"),
    (1, "controller (OSC, per substep)", "robosuite.robots.single_arm:SingleArm.control"),
    (1, "observables (per substep)", "robosuite.environments.base:MujocoEnv._update_observables"),
    (2, "camera render, RGB (MjSim.render)", "robosuite.utils.binding_utils:MjSim.render"),
    (0, "observation for a request (frames, state)", "evaluation.observation:wire_observation"),
    (0, "request (encode, send, wait, decode)", "serving.client:PolicyClient.infer"),
]
RECORD_PARTS = [
    (0, "episode start (soft reset, seeded placement, camera move)", "libero_sim.episode_start:place_fresh"),
    (0, "10 settle steps (the last one renders)", "libero_sim.episode_start:settle"),
    (0, "env.step", "robosuite.environments.base:MujocoEnv.step"),
    (1, "physics (MjSim.step: MuJoCo substeps)", "robosuite.utils.binding_utils:MjSim.step"),
    (1, "controller (OSC, per substep)", "robosuite.robots.single_arm:SingleArm.control"),
    (1, "observables (per substep)", "robosuite.environments.base:MujocoEnv._update_observables"),
    (2, "camera render, RGB and depth (MjSim.render)", "robosuite.utils.binding_utils:MjSim.render"),
    (0, "scripted policy", "libero_sim.scripted_policy:ScriptedPickPlace.__call__"),
    (0, "camera frames (flips, depth to metres, K, pose)", "libero_sim.simulator:camera_frames"),
    (0, "fresh-placement check against the init states", "libero_sim.episode_start:matching_init_state"),
    (0, "writing the episode (LeRobot)", "libero_sim.recording_parts:write_part"),
    (1, "add_frame (frames to PNG files)", "lerobot.datasets.lerobot_dataset:LeRobotDataset.add_frame"),
    # LeRobot encodes the videos (RGB AV1, depth HEVC) in worker processes, which cProfile does not see.
    (1, "save_episode (waiting for the encoders, parquet)", "lerobot.datasets.lerobot_dataset:LeRobotDataset.save_episode"),
]


def cumulative(stats: pstats.Stats, target: str) -> float:
    """Seconds spent inside the function `module:qualified.name` (cumulative; recursive calls are
    counted once by cProfile); 0 where it was not called."""
    module, qualname = target.split(":")
    function = importlib.import_module(module)
    for name in qualname.split("."):
        function = getattr(function, name)
    code = inspect.unwrap(function).__code__
    key = (code.co_filename, code.co_firstlineno, code.co_name)
    return stats.stats[key][3] if key in stats.stats else 0.0


def table(stats: pstats.Stats, parts: list, wall: float, unit: str, count: int) -> str:
    lines = [f"| part | s | share | ms per {unit} |", "|---|---:|---:|---:|"]
    for indent, label, target in parts:
        s = cumulative(stats, target)
        lines.append(f"| {'&nbsp;' * 4 * indent}{label} | {s:.2f} | {s / wall:.0%} | {1000 * s / count:.2f} |")
    lines.append(f"| whole (wall) | {wall:.2f} | 100% | {1000 * wall / count:.2f} |")
    return "\n".join(lines)


def profile_eval(steps: int, trials: int) -> str:
    from support.fake_policy_server import FakeServer, KnownActions

    from evaluation.protocol import TrialSpec
    from evaluation.trial import EnvPool, EvalRunConfig, run_trial

    envs = EnvPool()
    with FakeServer(KnownActions(horizon=8)) as server, tempfile.TemporaryDirectory() as tmp:
        config = EvalRunConfig(server=server.url, out=tmp, max_steps_override=steps)
        run_trial(TrialSpec("libero_object", 0, 0), config, envs)
        profiler, t0 = cProfile.Profile(), time.perf_counter()
        records = [profiler.runcall(run_trial, TrialSpec("libero_object", 0, k), config, envs) for k in range(1, trials + 1)]
        wall = time.perf_counter() - t0
    envs.close()
    policy_steps = sum(r["steps"] for r in records)
    head = f"{trials} trials of {steps} policy steps (+10 wait steps each), chunks of 8 executing 5"
    return head + "\n\n" + table(pstats.Stats(profiler), EVAL_PARTS, wall, "policy step", policy_steps)


def profile_record(episodes: int) -> str:
    from libero_sim.placements import FRESH
    from libero_sim.recording_plan import Recording, task_episodes
    from libero_sim.scripted_rollout import EpisodeRecorder

    parts = Path(tempfile.mkdtemp())
    try:
        plan = task_episodes([("libero_object", 0)], episodes + 1, FRESH)
        episode_recorder = EpisodeRecorder(Recording(episodes=tuple(plan)), parts)
        episode_recorder(plan[0])
        profiler, t0 = cProfile.Profile(), time.perf_counter()
        results = [profiler.runcall(episode_recorder, episode) for episode in plan[1:]]
        wall = time.perf_counter() - t0
        episode_recorder.close()
    finally:
        shutil.rmtree(parts, ignore_errors=True)
    frames = sum(r.frames for r in results)
    head = f"{episodes} episodes, {frames} frames, {sum(r.failures for r in results)} failed attempts"
    return head + "\n\n" + table(pstats.Stats(profiler), RECORD_PARTS, wall, "frame", frames)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=["eval", "record"])
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--trials", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=2)
    args = parser.parse_args()
    print(profile_eval(args.steps, args.trials) if args.what == "eval" else profile_record(args.episodes))


if __name__ == "__main__":
    main()

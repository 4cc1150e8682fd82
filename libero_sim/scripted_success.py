"""The scripted policy's success at first attempt from a placement choice: for each task, episodes
0..N-1 start where `record-libero` would start them at attempt 0 (the same seed, placement and
refusal of packaged init states) and run the recorder's scripted episode with the cameras off (the
script reads the simulator, never an image, and rendering changes no physics). So the rate is what a
`--keep all` recording with these flags would keep as successful, at a fraction of its cost.

    python -m libero_sim.scripted_success --tasks libero_object:0,libero_object:1 --episodes-per-task 30 \\
        --placements wide [--placement-radius 0.06] [--seed 0] [--max-steps 280] --out runs/scripted_wide.jsonl

One JSON line per episode (task, slot, placement seed, success, steps, objects_start), appended
as each ends, after a first line holding the request: a rerun skips the episodes already there,
and a rerun with another request is refused. It prints the rate per task when it ends.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

from cache_schemas.errors import G3VLAError
from libero_sim import simulator
from libero_sim.episode_start import matching_init_state, place_fresh, settle
from libero_sim.placements import BENCHMARK, DEFAULT_RADIUS_M, RECORDING_CHOICES, check_on_tasks, objects_start, resolve, widened
from libero_sim.recording_plan import MAX_STEPS, SEED, Episode, parse_tasks, placement_seed
from libero_sim.scripted_policy import pick_place_goal
from libero_sim.scripted_rollout import scripted_episode


def run_episode(env, episode: Episode, seed: int, bands, max_steps: int) -> dict:
    """Attempt 0 of a recording's episode, cameras off; its line."""
    t0 = time.perf_counter()
    env_seed = placement_seed(seed, episode, attempt=0)
    with simulator.rendering(env, on=False):
        with widened(env, bands):
            placed = place_fresh(env, env_seed)
        if (same := matching_init_state(env, env.get_sim_state(), episode.suite, episode.task_id)) is not None:
            raise RuntimeError(f"{episode.name}: the placement of seed {env_seed} is packaged init state {same}")
        objects = objects_start(env)
        steps = sum(1 for _ in scripted_episode(env, pick_place_goal(episode.suite, episode.task_id), settle(env, placed), max_steps))
        success = bool(env.check_success())
    return {
        "suite": episode.suite,
        "task_id": episode.task_id,
        "slot": episode.slot,
        "placement_seed": env_seed,
        "success": success,
        "steps": steps,
        "objects_start": objects,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def rates(lines: list[dict]) -> dict[str, tuple[int, int]]:
    """Successes and episodes per task."""
    out: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    for line in lines:
        row = out[f"{line['suite']}:{line['task_id']}"]
        row[0] += line["success"]
        row[1] += 1
    return {task: (wins, n) for task, (wins, n) in out.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", required=True, help="SUITE:ID,...")
    parser.add_argument("--episodes-per-task", type=int, default=30)
    parser.add_argument(
        "--placements", default="wide", help=f"{', '.join(c for c in RECORDING_CHOICES if c != BENCHMARK)} or a JSON file of rings"
    )
    parser.add_argument("--placement-radius", type=float, default=None, help=f"wide's half-width in metres [default: {DEFAULT_RADIUS_M}]")
    parser.add_argument("--seed", type=int, default=SEED, help="the recording seed")
    parser.add_argument("--max-steps", type=int, default=MAX_STEPS)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    try:
        tasks = parse_tasks(args.tasks)
        named = resolve(args.placements, args.placement_radius, "--placements", [c for c in RECORDING_CHOICES if c != BENCHMARK])
        check_on_tasks(named, tasks, "--placements")
    except G3VLAError as exc:
        sys.exit(f"error: {exc}")
    request = {
        "request": {
            "tasks": [list(t) for t in tasks],
            "episodes_per_task": args.episodes_per_task,
            "placements": named.as_dict(),
            "seed": args.seed,
            "max_steps": args.max_steps,
        }
    }
    lines = [json.loads(t) for t in args.out.read_text().splitlines() if t.strip()] if args.out.is_file() else []
    if lines and lines[0] != json.loads(json.dumps(request)):
        sys.exit(f"error: {args.out} holds episodes of another request ({lines[0]}); use another --out")
    done = {(line["suite"], line["task_id"], line["slot"]) for line in lines[1:]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("a") as out:
        if not lines:
            out.write(json.dumps(request) + "\n")
            lines.append(request)
        for suite, task_id in tasks:
            todo = [k for k in range(args.episodes_per_task) if (suite, task_id, k) not in done]
            if not todo:
                continue
            env = simulator.make_env(suite, task_id, size=64, depth=False, hard_reset=False)
            try:
                for k in todo:
                    line = run_episode(env, Episode(suite, task_id, k, None), args.seed, named.bands, args.max_steps)
                    out.write(json.dumps(line) + "\n")
                    out.flush()
                    lines.append(line)
                    print(
                        f"{suite}:{task_id} episode {k}: {'success' if line['success'] else 'failure'} in {line['steps']} steps, "
                        f"{line['seconds']} s",
                        file=sys.stderr,
                        flush=True,
                    )
            finally:
                env.close()
    for task, (wins, n) in rates(lines[1:]).items():
        print(f"{task}: {wins}/{n} successful at first attempt ({wins / n:.0%})")


if __name__ == "__main__":
    main()

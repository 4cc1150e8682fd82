"""The scripted policy's in-process success, the reference the harness is validated against.

Deliberately independent of the harness's trial loop: the recorder's episode start, then
ScriptedPickPlace on the live env one step at a time, with the same step limits and success
(`done`); actions rounded to float32 as the wire carries them. Records go to a results folder in
the harness's format, so `g3vla-eval report` reads both, and `compare` lists trials that differ.

    python -m evaluation.scripted_reference --suites libero_object,libero_spatial --tasks 0,1,2 --trials-per-task 10 --out DIR
    python -m evaluation.scripted_reference --compare HARNESS_DIR --out DIR
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from evaluation import protocol
from evaluation.results import ResultsLog, pending, read_results, trial_key
from evaluation.trial import EnvPool, EvalRunConfig, Outcome, trial_record
from libero_sim import simulator
from libero_sim.episode_start import EpisodeSpec, start_episode
from libero_sim.scripted_policy import LiveGeometry, ScriptedPickPlace, pick_place_goal


def reference_trial(spec: protocol.TrialSpec, config: EvalRunConfig, envs: EnvPool) -> dict:
    started, t0 = time.time(), time.perf_counter()
    env = envs.get(spec.suite, spec.task_id)
    np.random.seed(config.seed)
    obs = start_episode(env, EpisodeSpec(spec.suite, spec.task_id, spec.init_state), config.seed)
    policy = ScriptedPickPlace(LiveGeometry(env), pick_place_goal(spec.suite, spec.task_id))
    outcome = Outcome()
    for _ in range(protocol.max_steps(spec.suite, config.max_steps_override)):
        with simulator.rendering(env, on=False):  # the script reads the simulator's state, never an image
            obs, _, done, _ = env.step(policy(obs).astype(np.float32).astype(np.float64))
        outcome.steps += 1
        if done:
            outcome.success = True
            break
    return trial_record(spec, config, outcome, None, time.perf_counter() - t0, started, None)


def compare(harness: Path, reference: Path) -> list[str]:
    """One line per trial present in both folders whose success or step count differs."""
    ref = {trial_key(r): r for r in read_results(reference)}
    lines = []
    for r in read_results(harness):
        other = ref.get(trial_key(r))
        if other is not None and (other["success"], other["steps"]) != (r["success"], r["steps"]):
            lines.append(
                f"{r['suite']} task {r['task_id']} trial {r['trial']}: harness {r['success']} in {r['steps']} steps "
                f"({r['error']}), in process {other['success']} in {other['steps']} steps"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suites", default="libero_object,libero_spatial")
    parser.add_argument("--tasks", default="0,1,2")
    parser.add_argument("--trials-per-task", type=int, default=10)
    parser.add_argument("--first-trial", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--compare", type=Path, default=None, help="A harness results folder to compare with --out.")
    args = parser.parse_args()
    if args.compare is not None:
        both = {trial_key(r) for r in read_results(args.compare)} & {trial_key(r) for r in read_results(args.out)}
        differ = compare(args.compare, args.out)
        print(f"{len(both)} trials in both; {len(differ)} differ")
        print("\n".join(differ))
        return
    config = EvalRunConfig(server="in-process", out=str(args.out), max_steps_override=args.max_steps)
    specs = [
        s
        for s in protocol.trial_specs(
            args.suites.split(","), [int(t) for t in args.tasks.split(",")], args.first_trial + args.trials_per_task
        )
        if s.trial >= args.first_trial
    ]
    envs = EnvPool()
    with ResultsLog(args.out) as log:
        for spec in tqdm(pending(specs, args.out), desc="reference trials"):
            log.append(reference_trial(spec, config, envs))
    envs.close()


if __name__ == "__main__":
    main()

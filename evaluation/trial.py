"""One trial of the protocol, the unit of work every executor runs: reset to init state k, wait,
then ask the server for a chunk, execute its first REPLAN_STEPS actions, ask again, until the env
says done or the suite's step limit. Any exception is a failed trial with its message, except the
server's: a dropped connection runs the trial again from its start, and a server that is gone or
refuses stops the run (its trials are not the policy's failures).

The cameras render only on the steps whose observation is sent (and on every step of a trial
whose video is kept), RGB only, and an env resets softly between trials: the same physics and the
same images as rendering everything and rebuilding the model at each reset, at a fraction of the
cost (docs/benchmarks.md)."""

from __future__ import annotations

import sys
import time
import traceback
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from evaluation import protocol
from evaluation.observation import server_cameras, wire_observation
from evaluation.protocol import TrialSpec
from evaluation.video import TrialVideo
from libero_sim import simulator
from libero_sim.camera_shift import LEVELS, CameraMove, CameraShift, camera_record, draw
from libero_sim.episode_start import place_fresh, place_from_init_state, settle
from libero_sim.placements import BENCHMARK, NamedPlacement, objects_start, trial_seed, widened
from libero_sim.served_scripted_policy import privileged_observation
from serving.client import PolicyClient, PolicyConnectionLost, PolicyRequestError, PolicyServerError
from serving.protocol import NOISE_SEED_KEY

if TYPE_CHECKING:
    from libero.libero.envs import OffScreenRenderEnv


RECONNECTS = 5  # connections that may drop in one trial, each followed by a rerun from its start


@dataclass(frozen=True)
class EvalRunConfig:
    """What every trial of a run shares (picklable: it travels to client processes and Ray tasks)."""

    server: str
    out: str
    seed: int = protocol.SEED
    max_steps_override: int | None = None
    videos_per_task: int = 0
    api_key: str | None = None
    connect_timeout_s: float = 120.0  # how long a trial waits for the server to accept it, at its start or after a drop
    camera_shifts: dict[str, CameraShift] = field(default_factory=dict)  # the run's shifts by name, besides the levels
    placement: NamedPlacement = NamedPlacement(BENCHMARK)  # where every trial's objects start (one per run)

    def camera_shift(self, name: str) -> CameraShift:
        return self.camera_shifts[name] if name in self.camera_shifts else LEVELS[name]


@dataclass
class Timing:
    """Seconds spent per part of a trial; `policy` is the server's own report, inside `request`."""

    reset: float = 0.0
    env_step: float = 0.0
    observation: float = 0.0
    request: float = 0.0
    policy: float = 0.0
    video: float = 0.0
    requests: int = 0

    def as_dict(self) -> dict[str, float]:
        return {k: round(v, 4) if isinstance(v, float) else v for k, v in self.__dict__.items()}


@dataclass
class Outcome:
    success: bool = False
    steps: int = 0
    timing: Timing = field(default_factory=Timing)
    camera: dict | None = None  # the agentview camera the trial ran with (camera_shift.camera_record)
    objects_start: dict[str, list[float]] | None = None  # free body -> [x, y, z, yaw] as placed (placements.objects_start)


class EnvPool:
    """The env of the task a process last ran (building one takes seconds; trials of a task reuse it)."""

    def __init__(self) -> None:
        self._key: tuple[str, int] | None = None
        self._env: OffScreenRenderEnv | None = None

    def get(self, suite: str, task_id: int) -> OffScreenRenderEnv:
        if self._key != (suite, task_id):
            self.close()
            # RGB only (no request carries depth), and soft resets: a hard one rebuilds the model
            # from XML (seconds), and the state a trial starts from is set in full by its init state.
            self._env = simulator.make_env(suite, task_id, protocol.IMAGE_SIZE, depth=False, hard_reset=False)
            self._key = (suite, task_id)
        return self._env

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
        self._env, self._key = None, None


def _server_ms(timing: Any) -> float:
    """The policy's own time from a reply's server_timing (openpi: infer_ms), in seconds."""
    if isinstance(timing, dict):
        for key in ("infer_ms", "policy_ms"):
            if isinstance(timing.get(key), int | float):
                return float(timing[key]) / 1000.0
    return 0.0


def _chunk(reply: dict[str, Any], action_dim: int) -> np.ndarray:
    actions = np.asarray(reply.get("actions"))
    if actions.ndim != 2 or actions.shape[0] < 1 or actions.shape[1] != action_dim or not np.all(np.isfinite(actions)):
        raise ValueError(f"the policy returned actions of shape {actions.shape}; expected (horizon >= 1, {action_dim}) finite values")
    return actions.astype(np.float64)


def rollout(
    env: OffScreenRenderEnv, client: PolicyClient, spec: TrialSpec, config: EvalRunConfig, video: TrialVideo | None = None
) -> Outcome:
    """The protocol's episode loop on an env of the spec's task."""
    outcome = Outcome()
    timing = outcome.timing
    cameras = server_cameras(client.metadata)
    privileged = bool(client.metadata.get("privileged"))
    prompt = simulator.task_language(spec.suite, spec.task_id)
    episode = f"{spec.suite}/{spec.task_id}/{spec.trial}/{uuid.uuid4().hex}"
    limit = protocol.max_steps(spec.suite, config.max_steps_override)

    t = time.perf_counter()
    # Seeded per trial rather than once per task (openpi), so a trial's outcome does not depend on
    # which trials ran before it in the same process: sharding and resuming change nothing.
    np.random.seed(config.seed)
    camera = CameraMove(config.camera_shift(spec.camera_shift), draw(config.seed, spec.suite, spec.task_id, spec.trial))
    obs, outcome.objects_start = start_trial(env, spec, config, camera)
    outcome.camera = camera_record(env)
    timing.reset = time.perf_counter() - t
    plan: deque[np.ndarray] = deque()
    frames = None
    while outcome.steps < limit:
        if not plan or video is not None:
            t = time.perf_counter()
            request, frames = wire_observation(env, obs, cameras, prompt, spec.withhold)
            timing.observation += time.perf_counter() - t
            if video is not None:
                t = time.perf_counter()
                video.add(frames if cameras else simulator.camera_frames(env, obs))
                timing.video += time.perf_counter() - t
        if not plan:
            t = time.perf_counter()
            if privileged:
                request.update(privileged_observation(env, obs, spec.suite, spec.task_id, episode, first=timing.requests == 0))
            timing.observation += time.perf_counter() - t
            request[NOISE_SEED_KEY] = protocol.noise_seed(config.seed, spec.suite, spec.task_id, spec.trial, timing.requests)
            t = time.perf_counter()
            reply = client.infer(request)
            timing.request += time.perf_counter() - t
            timing.policy += _server_ms(reply.get("server_timing"))
            timing.requests += 1
            plan.extend(_chunk(reply, simulator.ACTION_DIM)[: protocol.REPLAN_STEPS])
        t = time.perf_counter()
        # Render only a step whose images are read: the one before the next request (the chunk's
        # last action) if the server wants a camera, or every step of a trial whose video is kept.
        with simulator.rendering(env, on=(bool(cameras) and len(plan) == 1) or video is not None):
            obs, _, done, _ = env.step(plan.popleft())
        timing.env_step += time.perf_counter() - t
        outcome.steps += 1
        if done:
            outcome.success = True
            break
    if video is not None:
        video.add(simulator.camera_frames(env, obs))
    return outcome


def start_trial(
    env: OffScreenRenderEnv, spec: TrialSpec, config: EvalRunConfig, camera: CameraMove
) -> tuple[dict[str, np.ndarray], dict[str, list[float]]]:
    """The episode start a recording uses too (libero_sim.episode_start): env.seed, reset, the
    camera moved, set_init_state(k) (benchmark placements) or the trial's own seeded placement
    (placements.trial_seed, never a recording's), then WAIT_STEPS no-op steps (gripper open).
    Returns the first observation and where the objects were placed. The camera's draw depends on
    (seed, task, trial) alone, not on the shift, so one trial at two shifts moves the camera the
    same way, further at the larger."""
    if spec.placements != config.placement.name:
        raise ValueError(f"trial of {spec.placements} placements in a run of {config.placement.name} placements")
    if spec.placements == BENCHMARK:
        placed = place_from_init_state(env, spec.suite, spec.task_id, spec.init_state, config.seed, camera)
    else:
        with widened(env, config.placement.bands):
            placed = place_fresh(env, trial_seed(config.seed, spec.suite, spec.task_id, spec.trial), camera)
    objects = objects_start(env)
    return settle(env, placed), objects


def run_trial(spec: TrialSpec, config: EvalRunConfig, envs: EnvPool) -> dict[str, Any]:
    """Run one trial and return its record; raises PolicyServerError when the server is gone.

    A connection that drops mid-trial (a server restarting, a network blink) is opened again and
    the trial run again from its start: it is seeded, so it is the same trial, and the drop was not
    the policy's failure. Only a server that stays unreachable (`PolicyClient`'s connect timeout),
    or drops one trial RECONNECTS + 1 times, stops the run.
    """
    started = time.time()
    t0 = time.perf_counter()
    lost: PolicyConnectionLost | None = None
    for drops in range(RECONNECTS + 1):
        video = TrialVideo(Path(config.out), spec) if spec.trial < config.videos_per_task else None
        try:
            outcome, error = _run_once(spec, config, envs, video)
            break
        except PolicyServerError as exc:  # gone or refusing: not the policy's failure
            if video is not None:
                video.abandon()
            if lost is not None and not isinstance(exc, PolicyConnectionLost):
                raise PolicyServerError(f"{lost}; then {exc}") from None
            if not isinstance(exc, PolicyConnectionLost) or drops == RECONNECTS:
                raise
            lost = exc
            print(
                f"warning: {exc}; {spec.suite} task {spec.task_id} trial {spec.trial} runs again from its start",
                file=sys.stderr,
                flush=True,
            )
    video_file = None
    if video is not None:
        video_file = str(video.finish("success" if outcome.success else "failure").relative_to(config.out))
    return trial_record(spec, config, outcome, error, time.perf_counter() - t0, started, video_file)


def _run_once(spec: TrialSpec, config: EvalRunConfig, envs: EnvPool, video: TrialVideo | None) -> tuple[Outcome, str | None]:
    """One try at a trial on a fresh connection: its outcome, and the error that ended it, if any."""
    try:
        env = envs.get(spec.suite, spec.task_id)
        with PolicyClient(config.server, config.api_key, connect_timeout_s=config.connect_timeout_s) as client:
            return rollout(env, client, spec, config, video), None
    except PolicyRequestError as exc:  # the policy failed on this request: the trial's failure
        return Outcome(), f"the policy server answered: {exc}"
    except PolicyServerError:
        raise
    except Exception as exc:  # noqa: BLE001 -- every other failure is the trial's, recorded
        error = f"{type(exc).__name__}: {exc}"
        tb = traceback.extract_tb(exc.__traceback__)
        if tb:
            error += f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})"
        envs.close()  # a broken env is not reused
        return Outcome(), error


def trial_record(
    spec: TrialSpec, config: EvalRunConfig, outcome: Outcome, error: str | None, wall_s: float, started: float | None, video: str | None
) -> dict[str, Any]:
    """The JSON line of a finished trial."""
    return {
        **spec.to_dict(),
        "task": simulator.task_language(spec.suite, spec.task_id),
        "init_state": spec.init_state,
        "seed": config.seed,
        "max_steps": protocol.max_steps(spec.suite, config.max_steps_override),
        "success": outcome.success,
        "steps": outcome.steps,
        "wall_s": round(wall_s, 3),
        "started_at": started,
        "error": error,
        "camera": outcome.camera,
        "objects_start": outcome.objects_start,
        "video": video,
        "timing": outcome.timing.as_dict(),
    }

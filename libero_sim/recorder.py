"""Record scripted LIBERO demonstrations in the real simulator into a LeRobot v3 dataset, with
depth and calibration.

A scripted pick-and-place policy drives LIBERO's packaged tasks using the ground-truth object
geometry (move above, descend, close, lift, carry, lower, release). Every control step becomes one
frame, at the control frequency (20 fps): observation before the step, the action taken. Images and
depth are pinhole-upright; per-frame K and camera-to-world follow the camera contract, so a reader
needs no flip for this source (stored_from_pinhole = none).

Where the objects start (`placements`, libero_sim/placements.py): `fresh` samples them with the
environment's own reset (the task's BDDL regions through robosuite's placement sampler) from a seed
of (recording seed, task, episode, attempt), never from one of the packaged init states that
evaluation starts from; so an evaluation of a policy trained on it measures generalisation, not
memorisation. `wide` and placement files draw from the same seed with the regions widened, refused
likewise; `benchmark` starts from the packaged init states.

A recording is a list of episodes, each recorded on its own into a finalized one-episode dataset
under `<root>.parts/` (by one process, or by N worker processes); when all are there, LeRobot's own
`aggregate_datasets` merges them, in the list's order, into `root`. An interrupted recording
resumes: the finished parts are kept and only the missing episodes are recorded. An episode's frames
depend only on its own seed, not on the worker that recorded it.
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
import logging
import multiprocessing
import os
import shutil
import sys
import time
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm.auto import tqdm

from cache_schemas.errors import DatasetError
from libero_sim import simulator
from libero_sim.camera_shift import CameraMove, NamedShift, camera_record, check_on_scenes, draw
from libero_sim.placements import BENCHMARK, FRESH, NamedPlacement, check_on_tasks, objects_start, resolve, widened
from libero_sim.scripted_policy import GRIPPER_OPEN, LiveGeometry, PickPlaceGoal, ScriptedPickPlace, pick_place_goal
from runtime.pool import TaskPool

if TYPE_CHECKING:
    from lerobot.datasets import LeRobotDataset
    from libero.libero.envs import OffScreenRenderEnv

log = logging.getLogger(__name__)

FPS = simulator.CONTROL_FREQ_HZ
# LIBERO's init states are not at rest (objects float or sink into the floor by centimetres);
# like LeRobot's LIBERO env, step no-op actions before the first recorded frame.
SETTLE_STEPS = 10
# LeRobot's lossless HEVC depth encoding (libx265 through PyAV) muxes a 1- or 2-frame video with a
# garbage decode timestamp and fails ("pts (0) < dts (...)"), 14 of 20 tries here; 3 frames never did.
MIN_EPISODE_FRAMES = 3


def dataset_features(size: int) -> dict[str, dict]:
    """The LeRobot features of a LIBERO recording (keys are the dataset contract of this source)."""
    features: dict[str, dict] = {}
    for camera in simulator.CAMERAS:
        features[f"observation.images.{camera}"] = {
            "dtype": "video",
            "shape": (size, size, 3),
            "names": ["height", "width", "channels"],
        }
        features[f"observation.depth.{camera}"] = {
            "dtype": "video",
            "shape": (size, size, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},  # LeRobot 0.6.1: 12-bit log-quantised lossless HEVC
        }
        # Flat vectors: LeRobot's stats reject 2-D per-frame features, and a key containing
        # "image" would be taken for an image.
        features[f"observation.calib.{camera}.intrinsics"] = {"dtype": "float32", "shape": (9,), "names": None}
        features[f"observation.calib.{camera}.extrinsics"] = {"dtype": "float32", "shape": (16,), "names": None}
    features["observation.state"] = {"dtype": "float32", "shape": (simulator.STATE_DIM,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (simulator.ACTION_DIM,), "names": None}
    return features


def dataset_frame(
    frames: dict[str, simulator.CameraFrame], state: np.ndarray, action: np.ndarray, task: str
) -> dict[str, object]:
    """One `add_frame` dict from the cameras and robot state of a step and the action taken."""
    frame: dict[str, object] = {}
    for camera, view in frames.items():
        frame[f"observation.images.{camera}"] = view.rgb
        frame[f"observation.depth.{camera}"] = view.depth[..., None]  # float32 metres
        frame[f"observation.calib.{camera}.intrinsics"] = view.K.astype(np.float32).reshape(9)
        frame[f"observation.calib.{camera}.extrinsics"] = view.c2w.astype(np.float32).reshape(16)
    frame["observation.state"] = np.asarray(state, dtype=np.float32)
    frame["action"] = np.asarray(action, dtype=np.float32)
    frame["task"] = task
    return frame


@contextlib.contextmanager
def partial_dataset(root: Path, repo_id: str, size: int) -> Iterator[LeRobotDataset]:
    """A LeRobot dataset written under `<root>.partial` and renamed to `root` once finalized, so an
    interrupted recording never leaves a folder that looks finished."""
    import av.logging
    from datasets import disable_progress_bars
    from lerobot.configs.video import DepthEncoderConfig
    from lerobot.datasets import LeRobotDataset

    # FFmpeg, x265 and SVT-AV1 report every encoded file on stderr, and Hugging Face datasets draws
    # a bar for every episode it writes, burying the progress bars.
    av.logging.set_level(av.logging.ERROR)
    disable_progress_bars()
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only
    depth_encoder = DepthEncoderConfig()
    depth_encoder.extra_options["x265-params"] += ":log-level=error"
    root = Path(root)
    if root.exists():
        raise DatasetError(f"{root} exists; a dataset is only written to a new folder (delete it or choose another)")
    partial = root.with_name(root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)  # left by an interrupted run; never resumed
    root.parent.mkdir(parents=True, exist_ok=True)
    dataset = LeRobotDataset.create(
        repo_id, FPS, dataset_features(size), root=partial, use_videos=True, video_backend="pyav", depth_encoder=depth_encoder
    )
    yield dataset
    dataset.finalize()
    partial.rename(root)


@dataclass(frozen=True)
class EpisodeSpec:
    suite: str
    task_id: int
    init_index: int


def episode_schedule(suites: Sequence[str], episodes: int, seed: int) -> list[EpisodeSpec]:
    """Which task and init state each episode uses: the suites take turns, each cycling through
    its pick-and-place tasks in a seeded order; each pass over a suite's tasks moves on to the
    next init state. So even two episodes cover two suites."""
    rng = np.random.default_rng(seed)
    per_suite = []
    for suite in suites:
        tasks = [t for t in range(simulator.num_tasks(suite)) if pick_place_goal(suite, t) is not None]
        if not tasks:
            raise ValueError(f"{suite} has no pick-and-place task")
        per_suite.append([tasks[i] for i in rng.permutation(len(tasks))])
    first_init = int(rng.integers(1 << 16))
    specs = []
    for k in range(episodes):
        suite, tasks = suites[k % len(suites)], per_suite[k % len(suites)]
        turn = k // len(suites)
        task_id = tasks[turn % len(tasks)]
        n_init = len(simulator.init_states(suite, task_id))
        specs.append(EpisodeSpec(suite, task_id, (first_init + turn // len(tasks)) % n_init))
    return specs


def start_episode(env: OffScreenRenderEnv, spec: EpisodeSpec, seed: int, camera: CameraMove | None = None) -> dict[str, np.ndarray]:
    """Reset to the spec's packaged init state (the camera moved by `camera`, if given) and let it
    settle; returns the first observation. This is also the evaluation protocol's start of a trial
    (openpi's: reset, init state, 10 no-op steps with the gripper open), so recorded frames and
    evaluation observations match."""
    return settle(env, place_from_init_state(env, spec.suite, spec.task_id, spec.init_index, seed, camera))


def place_from_init_state(env: OffScreenRenderEnv, suite: str, task_id: int, init_index: int, seed: int,
                          camera: CameraMove | None = None) -> dict[str, np.ndarray]:
    env.seed(seed)
    with simulator.rendering(env, on=False):  # settle renders the first frame; these images are never read
        simulator.reset(env)
        if camera is not None:  # after the reset, from the nominal camera
            camera.apply(env)
        return env.set_init_state(simulator.init_states(suite, task_id)[init_index])


@dataclass(frozen=True)
class Step:
    obs: dict[str, np.ndarray]  # observation before the action
    sim_state: np.ndarray  # flattened MuJoCo state the observation was rendered from
    action: np.ndarray  # (7,) action taken from it


def scripted_episode(
    env: OffScreenRenderEnv, goal: PickPlaceGoal, obs: dict[str, np.ndarray], max_steps: int
) -> Iterator[Step]:
    """Run the scripted policy from `obs`, one Step per control step, until the task succeeds,
    the script ends, or `max_steps`. The simulator still holds a step's state while it is being
    consumed (read its cameras then); afterwards `env.check_success()` tells the outcome."""
    policy = ScriptedPickPlace(LiveGeometry(env), goal)
    for _ in range(max_steps):
        action = policy(obs)
        yield Step(obs=obs, sim_state=env.get_sim_state(), action=action)
        obs, _, _, _ = env.step(action)
        if env.check_success() or policy.done:
            return




KEEP = ("successful", "all")
MAX_ATTEMPTS = 10  # placements tried per episode under --keep successful before it is given up
# A fresh placement closer than this (every object, metres) to a packaged init state's counts as
# that init state; sampled positions are continuous, so this only catches a sampler that replays them.
SAME_PLACEMENT_M = 1e-3
RECORDING_FILE = "meta/g3vla_recording.json"  # beside LeRobot's metadata; LeRobot never reads it


@dataclass(frozen=True)
class Episode:
    """One episode of a recording: its task, its place among the recording's episodes of that task
    (`slot`), and where its objects start: a packaged init state, or None for a fresh placement."""

    suite: str
    task_id: int
    slot: int
    init_index: int | None

    @property
    def name(self) -> str:
        return f"{self.suite}-task{self.task_id:02d}-ep{self.slot:04d}"


@dataclass(frozen=True)
class Recording:
    """What to record; two recordings are the same when these are (a rerun must match)."""

    episodes: tuple[Episode, ...]
    max_steps: int = 220
    size: int = 256
    seed: int = 0
    keep: str = "successful"
    repo_id: str = "g3vla/libero_sim"
    camera: NamedShift = NamedShift("none")  # the agentview camera's randomization, drawn per episode attempt
    # Where the objects start; the episodes' init_index already says fresh or benchmark.
    placements: NamedPlacement = NamedPlacement(FRESH)

    def as_dict(self) -> dict:
        d = json.loads(json.dumps(asdict(self)))
        if self.placements.bands is None:  # fresh or benchmark: a request as written before widened placements
            del d["placements"]
        return d


@dataclass(frozen=True)
class EpisodeResult:
    episode: Episode
    frames: int  # 0: no attempt succeeded (under --keep successful), nothing kept
    success: bool
    failures: int  # attempts that failed before the kept one
    placement_seed: int | None  # the fresh placement's env seed, None for a packaged init state
    objects_start: dict[str, list[float]]  # free body -> [x, y, z, yaw] as placed (placements.objects_start)
    seconds: float
    camera: dict | None = None  # the moved camera as the simulator held it (camera_shift.camera_record); None: not moved


def parse_tasks(text: str) -> list[tuple[str, int]]:
    """'libero_object:0,libero_object:1' -> [(suite, task_id), ...], checked against LIBERO: the
    suite exists, the task id is in range and the task is one the scripted policy can do."""
    tasks = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        suite, sep, task = item.partition(":")
        if not sep or not task.isdigit():
            raise DatasetError(f"--tasks {item!r}: expected SUITE:ID, e.g. libero_object:0")
        tasks.append(check_task(suite, int(task)))
    if not tasks:
        raise DatasetError("--tasks names no task")
    if len(set(tasks)) != len(tasks):
        raise DatasetError(f"--tasks {text!r} names a task twice")
    return tasks


def check_task(suite: str, task_id: int) -> tuple[str, int]:
    check_suite(suite)
    n = simulator.num_tasks(suite)
    if not 0 <= task_id < n:
        raise DatasetError(f"{suite} has tasks 0-{n - 1}, not {task_id}")
    if pick_place_goal(suite, task_id) is None:
        raise DatasetError(f"{suite}:{task_id} ('{simulator.task_language(suite, task_id)}') is not one pick-and-place; the scripted recorder cannot do it")
    return suite, task_id


def task_episodes(tasks: Sequence[tuple[str, int]], per_task: int, placements: str) -> list[Episode]:
    """`per_task` episodes of each task, task by task; benchmark placements take the packaged init
    states in order."""
    episodes = []
    for suite, task_id in tasks:
        n_init = len(simulator.init_states(suite, task_id)) if placements == BENCHMARK else 0
        episodes += [Episode(suite, task_id, k, k % n_init if n_init else None) for k in range(per_task)]
    return episodes


def scheduled_episodes(suites: Sequence[str], episodes: int, seed: int, placements: str) -> list[Episode]:
    """`--episodes N --suites ...`: the tasks of `episode_schedule`, each episode's slot counted per
    task; benchmark placements keep the schedule's init states."""
    out, seen = [], {}
    for spec in episode_schedule(suites, episodes, seed):
        key = (spec.suite, spec.task_id)
        slot = seen[key] = seen.get(key, -1) + 1
        out.append(Episode(spec.suite, spec.task_id, slot, spec.init_index if placements == BENCHMARK else None))
    return out


def placement_seed(seed: int, episode: Episode, attempt: int) -> int:
    """The env seed of a fresh placement: a function of the recording seed, the task, the slot and
    the attempt alone, so the episode is the same whichever worker records it."""
    entropy = [seed, zlib.crc32(episode.suite.encode()), episode.task_id, episode.slot, attempt]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def place_fresh(env: OffScreenRenderEnv, env_seed: int, camera: CameraMove | None = None) -> dict[str, np.ndarray]:
    """Reset with the environment's own placement sampler, seeded (LIBERO's `seed` seeds NumPy's
    global generator, which the samplers draw from, and a soft reset draws as a hard one does),
    then move the camera, if asked."""
    env.seed(env_seed)
    with simulator.rendering(env, on=False):  # settle renders the first frame; these images are never read
        obs = simulator.reset(env)
        if camera is not None:
            camera.apply(env)
    return obs


def settle(env: OffScreenRenderEnv, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """No-op steps with the gripper open; returns the observation after them (only the last step
    renders the cameras: the others' images are never read)."""
    idle = np.zeros(simulator.ACTION_DIM)
    idle[-1] = GRIPPER_OPEN
    for step in range(SETTLE_STEPS):
        with simulator.rendering(env, on=step == SETTLE_STEPS - 1):
            obs, _, _, _ = env.step(idle)
    return obs


def matching_init_state(env: OffScreenRenderEnv, state: np.ndarray, suite: str, task_id: int) -> int | None:
    """The packaged init state whose objects all sit within SAME_PLACEMENT_M of `state`'s, if any."""
    now = simulator.free_body_positions(env, state)
    for k, packaged in enumerate(simulator.init_states(suite, task_id)):
        then = simulator.free_body_positions(env, packaged)
        if all(np.linalg.norm(now[b] - then[b]) < SAME_PLACEMENT_M for b in now):
            return k
    return None


class EpisodeRecorder:
    """Records episodes into their part datasets; keeps the env of the task it last recorded."""

    def __init__(self, recording: Recording, parts: Path, progress: bool = False) -> None:
        self.recording, self.parts, self.progress = recording, Path(parts), progress
        self.env: OffScreenRenderEnv | None = None
        self.task: tuple[str, int] | None = None

    def __call__(self, episode: Episode) -> EpisodeResult:
        t0 = time.perf_counter()
        if self.task != (episode.suite, episode.task_id):
            self.close()
            # Soft resets: a hard one rebuilds the model from XML (seconds), and a soft one places
            # the objects from the same seeded draws (simulator.reset).
            env = simulator.make_env(episode.suite, episode.task_id, self.recording.size, hard_reset=False)
            self.env, self.task = env, (episode.suite, episode.task_id)
        failures = 0
        for attempt in range(MAX_ATTEMPTS if episode.init_index is None else 1):
            env_seed = placement_seed(self.recording.seed, episode, attempt) if episode.init_index is None else None
            camera = CameraMove(self.recording.camera.shift, draw(self.recording.seed, episode.suite, episode.task_id, episode.slot, attempt))
            frames, objects, success = self._attempt(episode, env_seed, camera)
            if success or self.recording.keep == "all":
                break
            failures += 1
            log.info("%s: attempt %d failed; trying a new placement", episode.name, attempt)
        keep = success or self.recording.keep == "all"
        moved = camera_record(self.env) if camera.shift.moves else None
        result = EpisodeResult(episode, len(frames) if keep else 0, success, failures, env_seed, objects, time.perf_counter() - t0, moved)
        write_part(self.parts, self.recording, result, frames if keep else [])
        return result

    def _attempt(self, episode: Episode, env_seed: int | None, camera: CameraMove) -> tuple[list[dict], dict[str, list[float]], bool]:
        env = self.env
        if env_seed is None:
            placed = place_from_init_state(env, episode.suite, episode.task_id, episode.init_index, self.recording.seed, camera)
        else:
            with widened(env, self.recording.placements.bands):
                placed = place_fresh(env, env_seed, camera)
        start = env.get_sim_state()
        if env_seed is not None and (same := matching_init_state(env, start, episode.suite, episode.task_id)) is not None:
            raise RuntimeError(f"{episode.name}: the fresh placement of seed {env_seed} is packaged init state {same}")
        objects = objects_start(env)
        obs = settle(env, placed)
        task = simulator.task_language(episode.suite, episode.task_id)
        frames = []
        for step in tqdm(scripted_episode(env, pick_place_goal(episode.suite, episode.task_id), obs, self.recording.max_steps),
                         desc=episode.name, total=self.recording.max_steps, unit="step", leave=False, disable=not self.progress):
            views = simulator.camera_frames(env, step.obs)
            frames.append(dataset_frame(views, simulator.robot_state(step.obs), step.action, task))
        return frames, objects, bool(env.check_success())

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = self.task = None


def write_part(parts: Path, recording: Recording, result: EpisodeResult, frames: list[dict]) -> None:
    """The episode's one-episode dataset (none when nothing is kept) and its result file, which
    marks the episode done: written last, so a part without it is recorded again."""
    part = parts / result.episode.name
    shutil.rmtree(part, ignore_errors=True)  # a dataset left by a run killed before its result file
    if frames:
        with partial_dataset(part, recording.repo_id, recording.size) as dataset:
            for frame in frames:
                dataset.add_frame(frame)
            # A pool worker is a daemon process, which may not start the encoders' processes; the
            # workers already encode side by side.
            dataset.save_episode(parallel_encoding=not multiprocessing.current_process().daemon)
    result_file = parts / f"{result.episode.name}.json"
    tmp = result_file.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(asdict(result)))
    tmp.replace(result_file)


def read_result(parts: Path, episode: Episode) -> EpisodeResult | None:
    path = parts / f"{episode.name}.json"
    if not path.is_file():
        return None
    d = json.loads(path.read_text())
    return EpisodeResult(**{**d, "episode": Episode(**d["episode"])})


def record_libero(
    root: Path,
    episodes: int = 2,
    suites: Sequence[str] = ("libero_object", "libero_spatial"),
    max_steps: int = 220,
    size: int = 256,
    seed: int = 0,
    repo_id: str = "g3vla/libero_sim",
    progress: bool = True,
    *,
    tasks: Sequence[tuple[str, int]] | None = None,
    episodes_per_task: int | None = None,
    placements: str | NamedPlacement = FRESH,
    keep: str = "successful",
    workers: int = 1,
    camera: NamedShift = NamedShift("none"),
) -> Path:
    """Record scripted pick-and-place episodes into a new LeRobot dataset at `root` and return it.

    The episodes are `episodes_per_task` of each of `tasks`, or else `episodes` cycling over the
    pick-and-place tasks of `suites` in a seeded order (`episode_schedule`). Under `keep`
    "successful" a failed episode is tried again from a new fresh placement (up to MAX_ATTEMPTS;
    benchmark placements have one each, and a failure there is dropped); "all" keeps every episode.
    `camera` moves the agentview camera once per episode attempt, drawn from the recording seed and
    the attempt, after the placement (libero_sim.camera_shift). `placements` is a choice's name
    (`wide` at its default radius) or a resolved one (libero_sim.placements).
    """
    if isinstance(placements, str):
        placements = resolve(placements, None, "--placements")
    if keep not in KEEP:
        raise DatasetError(f"--keep {keep!r}: expected one of {', '.join(KEEP)}")
    if max_steps < MIN_EPISODE_FRAMES:
        raise DatasetError(f"--max-steps {max_steps}: an episode needs at least {MIN_EPISODE_FRAMES} frames (LeRobot's depth video encoder fails on fewer)")
    if workers < 1:
        raise DatasetError(f"--workers {workers}: need at least 1")
    if tasks is not None:
        if episodes_per_task is None or episodes_per_task < 1:
            raise DatasetError("--episodes-per-task must be at least 1")
        plan = task_episodes([check_task(s, t) for s, t in tasks], episodes_per_task, placements.name)
    else:
        if episodes < 1:
            raise DatasetError(f"--episodes {episodes}: need at least 1")
        for suite in suites:
            check_suite(suite)
        plan = scheduled_episodes(suites, episodes, seed, placements.name)
    scenes = sorted({(e.suite, e.task_id) for e in plan})
    check_on_scenes(camera, scenes, "--camera-randomization")
    check_on_tasks(placements, scenes, "--placements")
    recording = Recording(tuple(plan), max_steps=max_steps, size=size, seed=seed, keep=keep, repo_id=repo_id, camera=camera, placements=placements)
    return record(root, recording, workers=workers, progress=progress)


def check_suite(suite: str) -> None:
    if suite not in simulator.PACKAGED_SUITES:
        raise DatasetError(f"unknown LIBERO suite '{suite}' (known: {', '.join(simulator.PACKAGED_SUITES)})")


def record(root: Path, recording: Recording, workers: int = 1, progress: bool = True) -> Path:
    """Record the episodes not yet in `<root>.parts`, then merge the parts into `root`."""
    root = Path(root)
    if root.exists():
        raise DatasetError(f"{root} exists; a dataset is only written to a new folder (delete it or choose another)")
    parts = root.with_name(root.name + ".parts")
    claim_parts(parts, recording)
    results = {e: r for e in recording.episodes if (r := read_result(parts, e)) is not None}
    todo = [e for e in recording.episodes if e not in results]
    t0 = time.perf_counter()
    bar = tqdm(total=len(recording.episodes), initial=len(results), desc="episodes", unit="ep", disable=not progress)

    def done(result: EpisodeResult) -> None:
        results[result.episode] = result
        failures = sum(r.failures + (r.frames == 0) for r in results.values())
        bar.set_postfix(success=f"{sum(r.success for r in results.values())}/{len(results)}", failed_attempts=failures, refresh=False)
        bar.update(1)
        log.info("%s: %d frames, success %s after %d failed attempts, %.1f s", result.episode.name, result.frames, result.success, result.failures, result.seconds)

    if workers == 1 or len(todo) <= 1:
        recorder = EpisodeRecorder(recording, parts, progress)
        try:
            for episode in todo:
                done(recorder(episode))
        finally:
            recorder.close()
    else:
        pool = TaskPool(functools.partial(EpisodeRecorder, recording, parts), min(workers, len(todo)), name="recorder",
                        affinity=lambda e: (e.suite, e.task_id))

        def lost(episode: Episode, why: str) -> None:
            raise DatasetError(f"{episode.name}: {why}; rerun to record the missing episodes")

        pool.run(todo, done, lost)
    bar.close()
    elapsed = time.perf_counter() - t0
    ordered = [results[e] for e in recording.episodes]
    merge_parts(root, parts, recording, ordered)
    kept = sum(r.frames > 0 for r in ordered)
    attempts = sum(r.failures + 1 for r in ordered)
    successes = sum(r.success for r in ordered)
    rate = len(todo) / elapsed * 60 if todo and elapsed > 0 else 0.0
    print(f"recorded {len(todo)} episodes in {elapsed:.0f} s ({rate:.1f} episodes/min; {len(ordered) - len(todo)} were already there); "
          f"kept {kept} of {len(ordered)}, {successes} successful; scripted success {successes}/{attempts} attempts -> {root}", file=sys.stderr)
    return root


def claim_parts(parts: Path, recording: Recording) -> None:
    """`parts` for this recording: made with its request, or left by an interrupted run of the same
    request; a different request there is an error (its parts are other episodes)."""
    request = parts / "request.json"
    if parts.is_dir() and request.is_file():
        if json.loads(request.read_text()) != recording.as_dict():
            raise DatasetError(f"{parts} holds an interrupted recording with other options; rerun it with those, or delete {parts}")
        return
    parts.mkdir(parents=True, exist_ok=True)
    tmp = request.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(recording.as_dict()))
    tmp.replace(request)


def merge_parts(root: Path, parts: Path, recording: Recording, results: list[EpisodeResult]) -> None:
    """LeRobot's `aggregate_datasets` over the kept parts in the recording's order, written under
    `<root>.partial` and renamed, with the per-episode record beside LeRobot's metadata."""
    from lerobot.datasets.aggregate import aggregate_datasets

    kept = [r for r in results if r.frames > 0]
    if not kept:
        raise DatasetError(f"no episode of the recording was kept (all {len(results)} failed); nothing written to {root}")
    partial = root.with_name(root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    names = [r.episode.name for r in kept]
    with _quiet_lerobot():
        aggregate_datasets([recording.repo_id] * len(kept), recording.repo_id, roots=[parts / n for n in names], aggr_root=partial)
    record_file = partial / RECORDING_FILE
    record_file.write_text(json.dumps({"recording": recording.as_dict(), "episodes": [asdict(r) for r in kept],
                                       "dropped": [asdict(r) for r in results if r.frames == 0]}, indent=1))
    partial.rename(root)
    shutil.rmtree(parts)


@contextlib.contextmanager
def _quiet_lerobot() -> Iterator[None]:
    """aggregate_datasets logs at INFO and draws a tqdm bar of its own for every step of the merge
    (this module's bar already counted the episodes); FFmpeg reports every remux."""
    import av.logging

    logger = logging.getLogger("lerobot")
    level = logger.level
    logger.setLevel(logging.WARNING)
    av.logging.set_level(av.logging.ERROR)
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            yield
    finally:
        logger.setLevel(level)


def recording_record(root: Path) -> dict | None:
    """What `record` wrote beside the dataset (the request, each kept episode's placement), if any."""
    path = Path(root) / RECORDING_FILE
    return json.loads(path.read_text()) if path.is_file() else None

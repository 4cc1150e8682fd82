"""Re-render LIBERO demonstrations (robomimic/LIBERO hdf5) into a LeRobot v3 dataset with depth and
calibration, in the recorder's layout (libero_sim/dataset_layout.py).

The demonstration files hold flattened MuJoCo states and actions per step (`data/demo_k/states`,
`data/demo_k/actions`) and the task in the attributes of `data`: `bddl_file_name` and
`bddl_file_content` (both layouts), `problem_info` (JSON with `language_instruction`), and
`env_args` (JSON with `bddl_file`, written by LIBERO's scripts/create_dataset.py) or `env_info`
(the raw collection layout of scripts/collect_demonstration.py). Each recorded state is set in the
simulator and both cameras are rendered from it; nothing is re-simulated, so the frames show
exactly the demonstrated states whatever the physics version.
"""

from __future__ import annotations

import json
import logging
import re
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm.auto import tqdm

from cache_schemas.errors import DatasetError
from libero_sim import simulator
from libero_sim.dataset_layout import MIN_EPISODE_FRAMES, dataset_frame, partial_dataset
from libero_sim.recording_plan import SIZE

if TYPE_CHECKING:
    import h5py
    from lerobot.datasets import LeRobotDataset
    from libero.libero.envs import OffScreenRenderEnv

log = logging.getLogger(__name__)


def _text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def demo_task(attrs: Mapping[str, Any], scratch: Path) -> tuple[Path, str]:
    """(BDDL file to build the env from, task instruction) for a demonstration file's `data` attributes.

    A packaged task is found by its file name (the stored path is the demo author's); otherwise
    the stored BDDL text is written under `scratch`. The instruction is LIBERO's file-name
    language for packaged tasks, as the LIBERO datasets write it, else the BDDL's own.
    """
    name = _text(attrs["bddl_file_name"]) if "bddl_file_name" in attrs else ""
    if not name and "env_args" in attrs:
        name = json.loads(_text(attrs["env_args"]))["bddl_file"]
    packaged = simulator.packaged_task(name) if name else None
    if packaged is not None:
        return simulator.bddl_path(*packaged), simulator.task_language(*packaged)
    content = _text(attrs.get("bddl_file_content", ""))
    if "(define" not in content:
        raise DatasetError(f"demonstration task {name!r} is not a packaged LIBERO task and the file holds no BDDL text")
    bddl = scratch / (Path(name).name or "task.bddl")
    bddl.write_text(content)
    language = json.loads(_text(attrs["problem_info"]))["language_instruction"] if "problem_info" in attrs else ""
    return bddl, language or Path(name).stem.replace("_", " ")


def _demo_keys(data: h5py.Group, demos: Sequence[str] | None) -> list[str]:
    """Demo groups in numeric order (demo_2 before demo_10), or the chosen ones as given."""
    if demos is not None:
        return list(demos)
    keys = [k for k in data.keys() if re.fullmatch(r"demo_\d+", k)]
    return sorted(keys, key=lambda k: int(k.split("_")[1]))


def _demo_files(paths: Sequence[Path]) -> list[Path]:
    """The demonstration files named: a file as given, a folder as its .hdf5 files in name order."""
    files: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir():
            found = sorted(path.glob("*.hdf5"))
            if not found:
                raise DatasetError(f"{path} holds no .hdf5 demonstration file")
            files += found
        elif path.is_file():
            files.append(path)
        else:
            raise DatasetError(f"no demonstration file or folder at {path}")
    return files


def _checked_demo_task(path: Path, demos: Sequence[str] | None, scratch: Path) -> tuple[Path, str]:
    """`demo_task` of a demonstration file, after checking that it has LIBERO's layout: the
    `data` group, and in it each demo group with as many states as actions."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError:
        raise DatasetError(f"{path} is not an HDF5 file") from None
    with f:
        data = f.get("data")
        if not isinstance(data, h5py.Group):
            raise DatasetError(f"{path} is not a LIBERO demonstration file: it has no 'data' group")
        keys = _demo_keys(data, demos)
        if not keys:
            raise DatasetError(f"{path} holds no demonstration: no data/demo_N group")
        for key in keys:
            _check_demo(path, data, key)
        return demo_task(data.attrs, scratch)


def _check_demo(path: Path, data: h5py.Group, key: str) -> None:
    """A demo group the replay can render: states and actions, one action per state, and enough of
    them for LeRobot's depth video encoder."""
    import h5py

    demo = data.get(key)
    arrays = [demo.get("states"), demo.get("actions")] if isinstance(demo, h5py.Group) else [None, None]
    if not all(isinstance(array, h5py.Dataset) for array in arrays):
        raise DatasetError(f"{path}: data/{key} is not a demonstration with states and actions")
    steps, actions = (len(array) for array in arrays)
    if steps != actions:
        raise DatasetError(f"{path}: data/{key} has {steps} states but {actions} actions")
    if steps < MIN_EPISODE_FRAMES:
        raise DatasetError(
            f"{path}: data/{key} has {steps} states; an episode needs at least {MIN_EPISODE_FRAMES} frames "
            "(LeRobot's depth video encoder fails on fewer)"
        )


def replay_libero_demos(
    hdf5_path: Path | Sequence[Path],
    root: Path,
    size: int = SIZE,
    repo_id: str = "g3vla/libero_replay",
    demos: Sequence[str] | None = None,
    progress: bool = True,
) -> Path:
    """Render every demonstration of one or more LIBERO hdf5 files (or folders of them) into a new
    dataset at `root`.

    One episode per demo, one frame per recorded state: the cameras rendered at that state, the
    robot state read from it, and the action recorded with it. `demos` picks demo groups by name
    (applied to every file). Every file is checked before anything is written. Returns `root`.
    """
    paths = _demo_files([hdf5_path] if isinstance(hdf5_path, (str, Path)) else hdf5_path)
    with tempfile.TemporaryDirectory(prefix="g3vla-bddl-") as scratch:
        # A folder per file: the stored BDDL texts of two files may share a file name.
        tasks = [_checked_demo_task(path, demos, Path(tempfile.mkdtemp(dir=scratch))) for path in paths]
        with partial_dataset(Path(root), repo_id, size) as dataset:
            for path, (bddl, task) in zip(paths, tasks, strict=True):
                _replay_file(path, bddl, task, demos, size, dataset, progress)
    return Path(root)


def _replay_file(
    path: Path, bddl: Path, task: str, demos: Sequence[str] | None, size: int, dataset: LeRobotDataset, progress: bool
) -> None:
    """Every chosen demo of one file, in one env built once for its task."""
    import h5py

    t0 = time.perf_counter()
    env = simulator.make_env_from_bddl(bddl, size)
    try:
        env.reset()  # builds the simulator once; every frame then sets its full state
        log.info("%s: env creation and reset %.1f s", path.name, time.perf_counter() - t0)
        with h5py.File(path, "r") as f:
            data = f["data"]
            for key in tqdm(_demo_keys(data, demos), desc=path.name, unit="demo", disable=not progress):
                _replay_demo(env, data[key], task, dataset, progress)
    finally:
        env.close()


def _replay_demo(env: OffScreenRenderEnv, demo: h5py.Group, task: str, dataset: LeRobotDataset, progress: bool) -> None:
    """One demo group as one episode: every recorded state rendered, with its recorded action."""
    states, actions = np.asarray(demo["states"]), np.asarray(demo["actions"])
    expected = env.get_sim_state().size
    if states.shape[1] != expected:
        raise DatasetError(
            f"{demo.name} stores MuJoCo states of size {states.shape[1]}, but this LIBERO/robosuite "
            f"builds the task with size {expected}: the demonstrations come from another model version"
        )
    steps = tqdm(zip(states, actions), desc=demo.name, total=len(states), leave=False, disable=not progress)
    for state, action in steps:
        obs = env.regenerate_obs_from_state(state)
        frames = simulator.camera_frames(env, obs)
        dataset.add_frame(dataset_frame(frames, simulator.robot_state(obs), action, task))
    dataset.save_episode()

"""A recording's parts and their merge. Each episode is recorded on its own into a finalized
one-episode dataset under `<root>.parts/`, beside a result file that marks it done; the folder holds
the request it was made for (`request.json`), so an interrupted recording resumes only with the same
request. When every episode is there, LeRobot's own `aggregate_datasets` merges the kept parts, in
the recording's order, into `root`, with the per-episode record (RECORDING_FILE) beside LeRobot's
metadata. Each episode keeps its own video files: packing them into shared mp4s remuxes the growing
file once per episode (up to LeRobot's 200 MB a file), a cost that grows with the square of the
recording (benchmarks/bench_merge.py).
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import multiprocessing
import shutil
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

from cache_schemas.errors import DatasetError
from libero_sim.dataset_layout import partial_dataset, quiet_encoders
from libero_sim.recording_plan import Episode, Recording

RECORDING_FILE = "meta/g3vla_recording.json"  # beside LeRobot's metadata; LeRobot never reads it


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
    with quiet_lerobot():
        aggregate_datasets(
            [recording.repo_id] * len(kept),
            recording.repo_id,
            roots=[parts / n for n in names],
            aggr_root=partial,
            concatenate_videos=False,
        )
    record_file = partial / RECORDING_FILE
    record_file.write_text(
        json.dumps(
            {
                "recording": recording.as_dict(),
                "episodes": [asdict(r) for r in kept],
                "dropped": [asdict(r) for r in results if r.frames == 0],
            },
            indent=1,
        )
    )
    partial.rename(root)
    shutil.rmtree(parts)


@contextlib.contextmanager
def quiet_lerobot() -> Iterator[None]:
    """aggregate_datasets logs at INFO and draws a tqdm bar of its own for every step of the merge
    (the recorder's bar already counted the episodes); FFmpeg reports every remux."""
    logger = logging.getLogger("lerobot")
    level = logger.level
    logger.setLevel(logging.WARNING)
    quiet_encoders()
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            yield
    finally:
        logger.setLevel(level)


def recording_record(root: Path) -> dict | None:
    """What `record` wrote beside the dataset (the request, each kept episode's placement), if any."""
    path = Path(root) / RECORDING_FILE
    return json.loads(path.read_text()) if path.is_file() else None

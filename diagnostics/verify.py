"""`g3vla-cache verify`: read every chunk of every done shard and say which shards are damaged.

Per shard, in parallel over shards: every array's shard file is read whole; its index and each of
its chunks are checked against their crc32c and against the cache's checksum table
(cache_schemas/checksums.py, which catches a shard file copied in from another cache) and the
table rows against the shard's seal (which catches one copied in with its table rows), each chunk
is decoded and checked against the array's shape, and the values against the attributes (episode
and frame indices within the dataset's episodes and in order, finite K, poses and targets). The
done marks must be 0 or 1, and the attributes must agree with the arrays' layout. Shards not done
hold nothing to check; they are listed apart, and a rerun of the build finishes them.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cache_schemas.checksums import CHECKSUMS, SEALS, columns, expected_crcs, layout_of, read_table_shard, repair_command, shard_seal
from cache_schemas.errors import DamagedCacheError
from cache_schemas.format import RESOLUTION, Cache, non_finite_float16, open_cache
from cache_schemas.shard_file import ShardDamage, ShardLayout, decode_chunk, read_shard_chunks

Problems = list[str]
# The arrays whose decoded values are checked against each other and the attributes (small ones).
_VALUE_CHECKED = ("episode_index", "frame_index", "K", "c2w", "valid")


def verify_cache(path: Path, workers: int | None = None, progress: bool = True) -> dict[str, Any]:
    t0 = time.perf_counter()
    cache = open_cache(Path(path), require_complete=False, check_checksums=False)
    names = columns(cache)
    layouts = {name: layout_of(cache.path, name) for name in [*names, CHECKSUMS]}
    marks = cache.array("shard_done")[:]
    seals = cache.array(SEALS)[:] if cache.has_seals else None
    done = np.flatnonzero(marks == 1)
    damaged: dict[int, Problems] = {int(s): [f"done mark is {int(marks[s])}, neither 0 nor 1"] for s in np.flatnonzero(marks > 1)}
    frames = 0
    workers = workers or len(os.sched_getaffinity(0))
    bar = tqdm(total=int(sum(np.diff(cache.shard_bounds(int(s)))[0] for s in done)), unit="frame", desc="verify", disable=not progress)
    with ThreadPoolExecutor(workers, thread_name_prefix="verify") as pool:
        for shard, problems, episodes in pool.map(lambda s: _check_shard(cache, layouts, int(s), seals), done):
            start, stop = cache.shard_bounds(shard)
            frames += stop - start
            bar.update(stop - start)
            if episodes is not None and episodes.size and episodes.max() >= cache.attrs["dataset"]["num_episodes"]:
                problems.append(
                    f"episode_index: episode {int(episodes.max())} but the dataset has {cache.attrs['dataset']['num_episodes']} episodes"
                )
            if problems:
                damaged.setdefault(shard, []).extend(problems)
    bar.close()
    seconds = time.perf_counter() - t0
    return {
        "path": str(cache.path),
        "frames": cache.num_frames,
        "shards": cache.num_shards,
        "shards_done": len(done),
        "not_done": [int(s) for s in np.flatnonzero(marks != 1) if int(s) not in damaged],
        "damaged": {str(s): damaged[s] for s in sorted(damaged)},
        "attribute_problems": _attribute_problems(cache, layouts),
        # What this cache cannot show (not damage): an older cache has no seals.
        "unchecked": []
        if seals is not None
        else [
            f"no {SEALS}: the cache predates shard seals, so a shard of another cache copied in "
            "together with its checksums cannot be told (a rebuild adds them)"
        ],
        "frames_checked": frames,
        "seconds": seconds,
        "frames_per_s": frames / seconds if seconds > 0 else 0.0,
        "repair": repair_command(cache.path, cache.attrs),
    }


def damaged_shards(report: dict[str, Any]) -> list[int]:
    return [int(s) for s in report["damaged"]]


def is_sound(report: dict[str, Any]) -> bool:
    return not report["damaged"] and not report["not_done"] and not report["attribute_problems"]


def _check_shard(
    cache: Cache, layouts: dict[str, ShardLayout], shard: int, seals: np.ndarray | None
) -> tuple[int, Problems, np.ndarray | None]:
    """(shard, what is wrong with it, its episode indices when they decode)."""
    problems: Problems = []
    try:
        table = read_table_shard(cache.path, cache.attrs, shard, layouts[CHECKSUMS])
    except DamagedCacheError:
        table = None  # the chunks are still checked against their own crc32c
        problems.append(f"{CHECKSUMS}: its shard does not read back")
    if table is not None and seals is not None and int(seals[shard]) != shard_seal(cache.attrs, shard, table):
        problems.append(f"{SEALS}: the shard's checksums are not sealed by this cache's key (a shard of another cache copied in?)")
    values = {}
    rows = np.diff(cache.shard_bounds(shard))[0]
    for a, name in enumerate(columns(cache)):
        layout = layouts[name]
        try:
            chunks = read_shard_chunks(layout, shard, None if table is None else expected_crcs(table, a, layout))
            decoded = [decode_chunk(layout, c) for c in chunks]  # each checked against the array's shape
        except ShardDamage as exc:
            problems.append(f"{name}: {exc}")
            continue
        if name == "targets" and any(non_finite_float16(d).any() for d in decoded):
            problems.append("targets: non-finite values")
        if name in _VALUE_CHECKED:
            values[name] = np.concatenate(decoded)[:rows]
    problems += _value_problems(values)
    return shard, problems, values.get("episode_index")


def _value_problems(values: dict[str, np.ndarray]) -> Problems:
    """Decoded values that no build writes (each array checked when it decoded)."""
    problems = []
    if "episode_index" in values and "frame_index" in values:
        ep, fr = values["episode_index"], values["frame_index"]
        same = ep[1:] == ep[:-1]
        if np.any(ep < 0) or np.any(np.diff(ep) < 0):
            problems.append("episode_index: not in order")
        if np.any(fr < 0) or np.any(np.diff(fr)[same] != 1):
            problems.append("frame_index: frames of an episode are not consecutive")
    for name in ("K", "c2w"):
        if name in values and not np.all(np.isfinite(values[name])):
            problems.append(f"{name}: non-finite values")
    if "K" in values and "valid" in values:
        K, valid = values["K"], values["valid"]
        if np.any((K[..., 0, 0] <= 0) & valid) or np.any((K[..., 1, 1] <= 0) & valid):
            problems.append("K: a focal length is not positive")
    return problems


def _attribute_problems(cache: Cache, layouts: dict[str, ShardLayout]) -> Problems:
    a, problems = cache.attrs, []
    if a["dataset"]["num_frames"] != cache.num_frames:
        problems.append(f"attributes: the dataset has {a['dataset']['num_frames']} frames, the cache {cache.num_frames}")
    if a["resolution"] != RESOLUTION or len(a["channels"]) != 4:
        problems.append(f"attributes: resolution {a['resolution']} and {len(a['channels'])} channels, not {RESOLUTION} and 4")
    for name, layout in layouts.items():
        if layout.shard_rows != cache.shard_size:
            problems.append(f"attributes: shard size {cache.shard_size}, but '{name}' is sharded by {layout.shard_rows}")
    return problems


def format_verify(report: dict[str, Any]) -> str:
    lines = [f"cache      {report['path']}"]
    lines.append(
        f"checked    {report['frames_checked']} frames of {report['shards_done']}/{report['shards']} done shards "
        f"in {report['seconds']:.1f} s ({report['frames_per_s']:.0f} frames/s)"
    )
    for problem in report["attribute_problems"]:
        lines.append(f"BAD        {problem}")
    for shard, problems in report["damaged"].items():
        lines.append(f"DAMAGED    shard {shard}: {'; '.join(problems)}")
    if report["not_done"]:
        lines.append(f"not done   shards {', '.join(map(str, report['not_done']))} (a rerun of the build finishes them)")
    for note in report["unchecked"]:
        lines.append(f"unchecked  {note}")
    if not report["damaged"] and not report["attribute_problems"]:
        lines.append("sound      every chunk of every done shard checks out")
    return "\n".join(lines)

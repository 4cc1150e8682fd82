"""Decode one episode's frames of a LeRobot video feature: the one frame lookup that the pipeline
(building a cache) and the trainer (for a cache without rgb) both use.

A frame lives at the episode's `from_timestamp` in its video file plus the row's `timestamp`
(docs/design.md, "Facts the code relies on"). Frames are decoded with PyAV directly, as lerobot's
pyav path does (seek to the keyframe before the first timestamp, decode forward, take the decoded
frame closest to each timestamp within the tolerance) but with the decoder's slice threads on and
each frame converted once, straight into the output array: lerobot's path (single-threaded, a torch
copy per frame, a stack, a transpose) cost 2.5x as much here (benchmarks/bench_stages.py). The frames
are the same: tests/test_video_decode.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cache_schemas.errors import DatasetError

TOLERANCE_S = 1e-4  # LeRobotDataset's default frame-timestamp tolerance


def episode_video(root: Path, meta, episode: int, key: str) -> tuple[Path, float]:
    """(video file, the episode's start time in it) of feature `key`; `meta` is lerobot's
    LeRobotDatasetMetadata."""
    if key not in meta.video_keys:
        raise DatasetError(f"'{key}' is not a video feature of {root}")
    path = Path(root) / meta.get_video_file_path(int(episode), key)
    return path, float(meta.episodes[int(episode)][f"videos/{key}/from_timestamp"])


def decode_episode_frames(
    path: Path, start: float, timestamps: np.ndarray, backend: str = "pyav", depth_info: dict | None = None
) -> np.ndarray:
    """Frames at `timestamps` (seconds into the episode) of one episode's video.

    RGB: (n, H, W, 3) uint8. Depth (`depth_info` = the feature's `info`): (n, H, W) float32 metres,
    NaN where the quantiser's end codes say "no depth" (the far clip or a hole), never a surface at
    exactly that distance. `backend` "pyav" is this module's decoder; "lerobot:<backend>" (or another
    lerobot backend's name) goes through lerobot's `decode_video_frames`.
    """
    ts = np.asarray([start + float(t) for t in timestamps], dtype=np.float64)
    is_depth = depth_info is not None
    try:
        codes = _decode_pyav(path, ts, is_depth) if backend == "pyav" else _decode_lerobot(path, ts, backend, is_depth)
    except DatasetError:
        raise
    except Exception as exc:  # noqa: BLE001 -- any decoder failure becomes one line for the user
        text = str(exc).strip()
        raise DatasetError(f"cannot decode {path}: {type(exc).__name__}: {text.splitlines()[0] if text else ''}") from None
    if codes.shape[0] != len(ts):
        raise DatasetError(f"{path}: decoded {codes.shape[0]} frames, expected {len(ts)}")
    return _dequantize(codes, depth_info) if is_depth else codes


def _decode_pyav(path: Path, ts: np.ndarray, is_depth: bool) -> np.ndarray:
    """(n, H, W, 3) uint8 RGB or (n, H, W) uint16 12-bit depth codes at the timestamps `ts`."""
    import av

    fmt = "gray12le" if is_depth else "rgb24"
    frames: list[np.ndarray] = []
    stamps: list[float] = []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        # Slice threads only: with frame threads, leaving the decode loop early (as here, at the last
        # wanted frame) can hang FFmpeg's avcodec_free_context waiting for its frame workers (seen in
        # the test suite). The decoder releases the GIL either way.
        stream.thread_type = "SLICE"
        container.seek(round(ts.min() / stream.time_base) - 1, backward=True, any_frame=False, stream=stream)
        last = ts.max()
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            stamp = float(frame.pts * stream.time_base)
            frames.append(frame.to_ndarray(format=fmt))
            stamps.append(stamp)
            if stamp >= last:
                break
    if not frames:
        raise DatasetError(f"{path}: no frame decoded in [{ts.min():.4f}, {ts.max():.4f}] s")
    # The decoded frame closest to each timestamp, which must be within the tolerance.
    dist = np.abs(ts[:, None] - np.asarray(stamps)[None, :])
    pick = dist.argmin(1)
    worst = dist[np.arange(len(ts)), pick].max()
    if worst >= TOLERANCE_S:
        raise DatasetError(f"{path}: a requested timestamp is {worst:.4f} s from the nearest frame (tolerance {TOLERANCE_S} s)")
    out = np.empty((len(ts), *frames[0].shape), frames[0].dtype)
    for i, k in enumerate(pick):
        out[i] = frames[k]
    return out


def _decode_lerobot(path: Path, ts: np.ndarray, backend: str, is_depth: bool) -> np.ndarray:
    from lerobot.datasets.video_utils import decode_video_frames

    frames = decode_video_frames(
        path, ts.tolist(), TOLERANCE_S, backend.removeprefix("lerobot:"), return_uint8=not is_depth, is_depth=is_depth
    ).numpy()
    return frames[:, 0] if is_depth else frames.transpose(0, 2, 3, 1)


def _dequantize(codes: np.ndarray, depth_info: dict) -> np.ndarray:
    """12-bit codes (n, H, W) -> float32 metres, through lerobot's own dequantiser."""
    import torch
    from lerobot.configs.video import DEPTH_QMAX, DepthEncoderConfig
    from lerobot.datasets.depth_utils import dequantize_depth

    enc = DepthEncoderConfig.from_video_info(depth_info)
    metres = dequantize_depth(
        torch.from_numpy(codes)[:, None],
        depth_min=enc.depth_min,
        depth_max=enc.depth_max,
        shift=enc.shift,
        use_log=enc.use_log,
        output_unit="m",
    )
    depth = metres.numpy()[:, 0].astype(np.float32)
    depth[(codes <= 0) | (codes >= DEPTH_QMAX)] = np.nan
    return depth

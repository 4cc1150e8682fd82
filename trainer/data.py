"""The training data: cache rows joined with the LeRobot frames of the same global index.

Row n of the cache is LeRobot global index n (DESIGN.md, "Cache format"), so a sample is

    cache:   targets (V, 4, H, W) float16, K, c2w, valid, and rgb (V, 3, H, W) uint8 when stored
    LeRobot: observation.state, the action chunk [n, n + T) within n's episode (padded past its
             end, with a pad mask, as LeRobot's delta_timestamps do), the task text

Opening checks, in order: the cache is a complete cache (cache_schemas.format.open_cache); its
dataset exists where the cache says (or where --dataset says); its fingerprint is the one the cache
was built from; the dataset's rows are the cache's rows. The LeRobot side is read once, through
lerobot's own `LeRobotDataset(download_videos=False)` and its `hf_dataset` columns, into memory
(a few numbers a frame); nothing is decoded from video when the cache holds `rgb`. Without `rgb`
the frames are decoded and converted as the pipeline does (video_frames.py).

Batches are read whole (`__getitems__`), so a DataLoader worker reads a batch in one call; the
big arrays go through cache_schemas/rows.py. The batch order is a function of (seed, global step) alone,
which is what makes `--resume` exact.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

from cache_schemas.errors import CacheError, DatasetError
from cache_schemas.fingerprint import dataset_fingerprint, profile_feature_keys
from cache_schemas.format import RESOLUTION, open_cache
from cache_schemas.rows import CacheRows
from trainer.data_spec import DataSpec
from trainer.video_frames import VideoFrames, cameras_from_attrs

STATE_KEY = "observation.state"
ACTION_KEY = "action"
_NORM_EPS = 1e-8  # LeRobot's MEAN_STD normalisation: (x - mean) / (std + eps)

Tokenizer = Callable[[list[str]], tuple[np.ndarray, np.ndarray]]


class CacheTrainingDataset(torch.utils.data.Dataset):
    def __init__(
        self,
        cache_path: Path,
        *,
        chunk_size: int,
        dataset_root: Path | None = None,
        allow_incomplete: bool = False,
        video_backend: str = "pyav",
    ):
        self.cache_path = Path(cache_path)
        cache = open_cache(self.cache_path, require_complete=not allow_incomplete)
        self.attrs = cache.attrs
        ds_attrs = self.attrs["dataset"]
        self.dataset_root = Path(dataset_root) if dataset_root is not None else Path(ds_attrs["root"])
        if not (self.dataset_root / "meta" / "info.json").is_file():
            hint = "" if dataset_root is not None else " (pass --dataset PATH if it has moved)"
            raise DatasetError(f"the dataset of cache {self.cache_path} is missing: no LeRobot dataset at {self.dataset_root}{hint}")
        now = dataset_fingerprint(self.dataset_root, profile_feature_keys(ds_attrs["profile"]))
        if now != ds_attrs["fingerprint"]:
            raise CacheError(
                f"the dataset at {self.dataset_root} is not the one cache {self.cache_path} was built from, or it has changed since "
                f"(fingerprint {now[:12]} != {ds_attrs['fingerprint'][:12]}); rebuild the cache"
            )
        lerobot = _open_lerobot(self.dataset_root, ds_attrs.get("repo_id"), video_backend)
        meta = lerobot.meta

        n = cache.num_frames
        for key in (STATE_KEY, ACTION_KEY):
            if key not in meta.features:
                raise DatasetError(f"{self.dataset_root} has no '{key}' feature, which training needs")
        cols = lerobot.hf_dataset.with_format("numpy").select_columns(
            ["index", "episode_index", "frame_index", "timestamp", "task_index", STATE_KEY, ACTION_KEY]
        )[:]
        if len(cols["index"]) != n or not np.array_equal(cols["index"], np.arange(n)):
            raise CacheError(f"{self.cache_path} has {n} rows but {self.dataset_root} has {len(cols['index'])} frames in another order")
        self.episode_index = cols["episode_index"].astype(np.int64)
        done = cache.done_mask()
        self.rows = np.concatenate([np.arange(*cache.shard_bounds(int(s))) for s in np.flatnonzero(done)]) if done.any() else np.empty(0, np.int64)
        if len(self.rows) == 0:
            raise CacheError(f"{self.cache_path} has no finished shard to train on")
        written = self.rows  # rows of unfinished shards hold fill values
        if not (np.array_equal(cache.array("episode_index")[:][written], self.episode_index[written])
                and np.array_equal(cache.array("frame_index")[:][written], cols["frame_index"][written])):
            raise CacheError(f"the rows of {self.cache_path} are not the frames of {self.dataset_root} (episode or frame index differs)")

        # LeRobot side, normalised with the dataset's own statistics (LeRobot's MEAN_STD).
        self.stats = {k: _mean_std(meta.stats, k, cols[k]) for k in (STATE_KEY, ACTION_KEY)}
        self.state = _normalise(cols[STATE_KEY], self.stats[STATE_KEY])
        self.action = _normalise(cols[ACTION_KEY], self.stats[ACTION_KEY])
        tasks = {int(i): str(t) for t, i in zip(meta.tasks.index, meta.tasks["task_index"], strict=True)}
        self.task = np.array([tasks[int(i)] for i in cols["task_index"]], dtype=object)
        self.episode_end = _episode_ends(self.episode_index)
        self.chunk_size = int(chunk_size)

        # Cache side: the small per-frame arrays in memory; the big ones by row.
        self.K = cache.array("K")[:]
        self.c2w = cache.array("c2w")[:]
        self.valid = cache.array("valid")[:]
        self.targets = CacheRows(self.cache_path / "targets")
        self.has_rgb = bool(self.attrs.get("has_rgb"))
        self.rgb = CacheRows(self.cache_path / "rgb") if self.has_rgb else None
        self.video = None
        if not self.has_rgb:
            self.video = VideoFrames(
                self.dataset_root, meta, cameras_from_attrs(self.attrs), self.episode_index, cols["timestamp"], int(self.attrs["resolution"]), video_backend
            )
        self.tau = float(self.attrs.get("gate_tau", 0.1))
        self.spec = DataSpec(
            cameras=tuple(cache.cameras),
            state_dim=int(self.state.shape[1]),
            action_dim=int(self.action.shape[1]),
            chunk_size=self.chunk_size,
            image_size=int(self.attrs.get("resolution", RESOLUTION)),
            fps=int(meta.fps),
        )
        self.tokenizer: Tokenizer | None = None

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.__getitems__([index]).items()}

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        """A whole batch of global indices at once."""
        rows = np.asarray(indices, dtype=np.int64)
        steps = rows[:, None] + np.arange(self.chunk_size)[None, :]
        end = self.episode_end[rows][:, None]
        action_is_pad = steps >= end
        steps = np.minimum(steps, end - 1)
        n, v, size = len(rows), self.spec.num_views, self.spec.image_size
        rgb = _batch_tensor((n, v, 3, size, size), torch.uint8)
        if self.rgb is not None:
            self.rgb.read(rows, out=rgb.numpy())
        else:
            rgb.numpy()[...] = self.video.read(rows)
        targets = _batch_tensor((n, *self.targets.frame_shape), torch.float16)
        self.targets.read(rows, out=targets.numpy())
        batch = {
            "index": rows,
            "K": self.K[rows],
            "c2w": self.c2w[rows],
            "valid": self.valid[rows],
            "state": self.state[rows],
            "actions": self.action[steps],
            "action_is_pad": action_is_pad,
        }
        if self.tokenizer is not None:
            batch["tokens"], batch["token_mask"] = self.tokenizer(list(self.task[rows]))
        return {"rgb": rgb, "targets": targets, **{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in batch.items()}}


def _batch_tensor(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised tensor; in a DataLoader worker, allocated in shared memory as torch's own
    collate does, so handing the batch to the main process copies nothing."""
    if torch.utils.data.get_worker_info() is None:
        return torch.empty(shape, dtype=dtype)
    numel = int(np.prod(shape))
    storage = torch.empty(0, dtype=dtype)._typed_storage()._new_shared(numel, device="cpu")
    return torch.empty(0, dtype=dtype).new(storage).resize_(shape)


def _open_lerobot(root: Path, repo_id: str | None, video_backend: str):
    from lerobot.datasets import LeRobotDataset

    logging.getLogger("lerobot").setLevel(logging.WARNING)
    try:
        # download_videos=False and every file on disk: nothing is fetched.
        return LeRobotDataset(repo_id or f"local/{root.name}", root=root, download_videos=False, video_backend=video_backend)
    except Exception as exc:  # noqa: BLE001 -- whatever LeRobot raises becomes one line for the user
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise DatasetError(f"cannot open the LeRobot dataset at {root}: {type(exc).__name__}: {first}") from None


def _mean_std(stats: dict | None, key: str, values: np.ndarray) -> dict[str, np.ndarray]:
    if stats and key in stats and "mean" in stats[key] and "std" in stats[key]:
        mean, std = np.asarray(stats[key]["mean"], np.float32), np.asarray(stats[key]["std"], np.float32)
    else:
        mean, std = values.mean(0).astype(np.float32), values.std(0).astype(np.float32)
    return {"mean": mean.reshape(-1), "std": std.reshape(-1)}


def _normalise(values: np.ndarray, stats: dict[str, np.ndarray]) -> np.ndarray:
    return ((values.astype(np.float32) - stats["mean"]) / (stats["std"] + _NORM_EPS)).astype(np.float32)


def _episode_ends(episode_index: np.ndarray) -> np.ndarray:
    """For each row, one past the last row of its episode (rows of an episode are contiguous)."""
    edges = np.flatnonzero(np.diff(episode_index)) + 1
    bounds = np.concatenate([edges, [len(episode_index)]])
    run = np.searchsorted(bounds, np.arange(len(episode_index)), side="right")
    return bounds[run]


# -- batch order ----------------------------------------------------------------------------------


def batch_rows(rows: np.ndarray, batch_size: int, seed: int, step: int) -> np.ndarray:
    """The rows of global step `step`: epochs are seeded permutations of `rows`, cut into batches."""
    per_epoch = max(1, len(rows) // batch_size)
    epoch, k = divmod(step, per_epoch)
    perm = np.random.default_rng([seed, epoch]).permutation(len(rows))
    if len(perm) < batch_size:  # a cache smaller than one batch: repeat it
        perm = np.resize(perm, batch_size)
    return rows[perm[k * batch_size : (k + 1) * batch_size]]


class StepBatches(torch.utils.data.Sampler):
    """Batches for global steps [start, stop)."""

    def __init__(self, rows: np.ndarray, batch_size: int, seed: int, start: int, stop: int):
        self.rows, self.batch_size, self.seed, self.start, self.stop = rows, batch_size, seed, start, stop

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start, self.stop):
            yield batch_rows(self.rows, self.batch_size, self.seed, step).tolist()


def _worker_init(_: int) -> None:
    import numcodecs.blosc

    numcodecs.blosc.use_threads = False  # blosc's thread pool does not survive fork
    torch.set_num_threads(1)


def _as_batch(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return batch  # __getitems__ already returns the collated batch


def make_loader(dataset: CacheTrainingDataset, *, batch_size: int, seed: int, start: int, stop: int, workers: int, pin_memory: bool = False) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader(
        dataset,
        batch_sampler=StepBatches(dataset.rows, batch_size, seed, start, stop),
        collate_fn=_as_batch,
        num_workers=workers,
        worker_init_fn=_worker_init if workers else None,
        pin_memory=pin_memory,
        prefetch_factor=2 if workers else None,
    )

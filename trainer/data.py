"""The training data: cache rows joined with the LeRobot frames of the same global index.

Row n of the cache is LeRobot global index n (docs/design.md, "Cache format"), so a sample is

    cache:   targets (V, 4, H, W) float16, K, c2w, valid, and rgb (V, 3, H, W) uint8 when stored
    LeRobot: observation.state, the action chunk [n, n + T) within n's episode (padded past its
             end, with a pad mask, as LeRobot's delta_timestamps do), the task text

Opening checks, in order: the cache is a complete cache (read through cache_schemas.reader); its
dataset exists where the cache says (or where --dataset says); its fingerprint is the one the cache
was built from (cache_schemas.format.check_fingerprint, the pipeline's check too); the dataset's
rows are the cache's rows. State, action and task go through trainer/transforms.py, the path the
inference side takes too. The LeRobot side is read once, through
lerobot's own `LeRobotDataset(download_videos=False)` and its `hf_dataset` columns, into memory
(a few numbers a frame); nothing is decoded from video when the cache holds `rgb`. Without `rgb`
the frames are decoded and converted as the pipeline does (video_frames.py).

Batches are read whole (`__getitems__`), so a DataLoader worker reads a batch in one call; the
big arrays go through the reader's row readers (cache_schemas/rows.py). The batch order is a function of (seed, global step) alone,
which is what makes `--resume` exact, at any number of ranks: each rank reads its share of it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cache_schemas.errors import CacheError, DatasetError
from cache_schemas.fingerprint import dataset_fingerprint, profile_feature_keys
from cache_schemas.format import RESOLUTION, check_fingerprint
from cache_schemas.lerobot_dataset import is_lerobot_dataset, open_lerobot_dataset
from cache_schemas.profiles import DatasetProfile
from cache_schemas.reader import CacheReader
from trainer.data_spec import DataSpec
from trainer.distributed import ONE_RANK, Ranks
from trainer.transforms import Normalisation, PolicyTransforms, Tokenizer, cameras_from_cache_attrs
from trainer.video_frames import VideoFrames, cameras_from_attrs


@dataclass(frozen=True)
class DatasetColumns:
    """The LeRobot side, every frame in global-index order (a few numbers a frame)."""

    index: np.ndarray
    episode_index: np.ndarray
    frame_index: np.ndarray
    timestamp: np.ndarray
    task: np.ndarray  # (N,) object: the task text of each frame
    state: np.ndarray  # (N, state_dim) as recorded
    action: np.ndarray  # (N, action_dim) as recorded


class CacheTrainingDataset(torch.utils.data.Dataset):
    def __init__(
        self,
        cache_path: Path,
        *,
        chunk_size: int,
        dataset_root: Path | None = None,
        allow_incomplete: bool = False,
        video_backend: str = "pyav",
        blind: bool = False,
        stateless: bool = False,
    ):
        self.cache_path = Path(cache_path)
        self.cache = CacheReader(self.cache_path, require_complete=not allow_incomplete)
        self.attrs = self.cache.attrs
        self.dataset_root = _dataset_root(self.cache, dataset_root)
        check_fingerprint(
            self.cache.cache, _fingerprint_now(self.dataset_root, self.attrs), str(self.dataset_root), remedy="rebuild the cache"
        )
        lerobot = open_lerobot_dataset(self.dataset_root, self.attrs["dataset"].get("repo_id"), video_backend)
        profile = DatasetProfile.from_attrs(self.attrs["dataset"]["profile"])
        columns = _read_columns(lerobot, self.dataset_root, profile)
        self.rows = _joined_rows(self.cache, columns, self.dataset_root)
        self.episode_index = columns.episode_index
        self.episode_end = _episode_ends(self.episode_index)
        self.chunk_size = int(chunk_size)

        # The observation-to-model path shared with inference (the policy sets the tokenizer).
        transforms = _training_transforms(self.attrs, lerobot.meta.stats, columns, profile)
        self.transforms = dataclasses.replace(transforms, blind=blind, stateless=stateless)
        self.state = self.transforms.states(columns.state)
        self.action = self.transforms.actions(columns.action)
        self.task = columns.task

        self.has_rgb = self.cache.has_rgb
        self.video = (
            None
            if self.has_rgb
            else VideoFrames(  # frames decoded only for a cache without rgb
                self.dataset_root,
                lerobot.meta,
                cameras_from_attrs(self.attrs),
                self.episode_index,
                columns.timestamp,
                self.transforms.image_size,
                video_backend,
            )
        )
        self.tau = float(self.attrs.get("gate_tau", 0.1))
        self.spec = DataSpec(
            cameras=tuple(self.cache.cameras),
            state_dim=int(self.state.shape[1]),
            action_dim=int(self.action.shape[1]),
            chunk_size=self.chunk_size,
            image_size=self.transforms.image_size,
            fps=int(lerobot.meta.fps),
        )

    @property
    def tokenizer(self) -> Tokenizer | None:
        return self.transforms.tokenizer

    @tokenizer.setter
    def tokenizer(self, tokenizer: Tokenizer | None) -> None:
        self.transforms = dataclasses.replace(self.transforms, tokenizer=tokenizer)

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
        if self.cache.rgb is not None:
            self.cache.rgb.read(rows, out=rgb.numpy())
        else:
            rgb.numpy()[...] = self.video.read(rows)
        targets = _batch_tensor((n, *self.cache.targets.frame_shape), torch.float16)
        self.cache.targets.read(rows, out=targets.numpy())
        extra = {"index": rows, "actions": self.action[steps], "action_is_pad": action_is_pad}
        batch = {"targets": targets, **{k: torch.from_numpy(np.ascontiguousarray(x)) for k, x in extra.items()}}
        model = self.transforms.model_batch(
            rgb, self.cache.K[rows], self.cache.c2w[rows], self.cache.valid[rows], self.state[rows], list(self.task[rows])
        )
        return {**model, **batch}


# -- opening: each check in its own step ----------------------------------------------------------


def _dataset_root(cache: CacheReader, given: Path | None) -> Path:
    """Where the cache's dataset is: --dataset, or where the cache says it was built from."""
    root = Path(given) if given is not None else Path(cache.attrs["dataset"]["root"])
    if not is_lerobot_dataset(root):
        hint = "" if given is not None else " (pass --dataset PATH if it has moved)"
        raise DatasetError(f"the dataset of cache {cache.path} is missing: no LeRobot dataset at {root}{hint}")
    return root


def _fingerprint_now(root: Path, attrs: dict) -> str:
    return dataset_fingerprint(root, profile_feature_keys(attrs["dataset"]["profile"]))


def _read_columns(lerobot, root: Path, profile: DatasetProfile) -> DatasetColumns:
    """The columns training reads; state and action are the features the cache's profile names
    (LeRobot's `observation.state` and `action` unless the dataset's differ, e.g. openpi's)."""
    meta = lerobot.meta
    for key in (profile.state_key, profile.action_key):
        if key not in meta.features:
            raise DatasetError(f"{root} has no '{key}' feature, which training needs")
    cols = lerobot.hf_dataset.with_format("numpy").select_columns(
        ["index", "episode_index", "frame_index", "timestamp", "task_index", profile.state_key, profile.action_key]
    )[:]
    tasks = {int(i): str(t) for t, i in zip(meta.tasks.index, meta.tasks["task_index"], strict=True)}
    return DatasetColumns(
        index=cols["index"],
        episode_index=cols["episode_index"].astype(np.int64),
        frame_index=cols["frame_index"],
        timestamp=cols["timestamp"],
        task=np.array([tasks[int(i)] for i in cols["task_index"]], dtype=object),
        state=cols[profile.state_key],
        action=cols[profile.action_key],
    )


def _training_transforms(attrs: dict, stats: dict | None, columns: DatasetColumns, profile: DatasetProfile) -> PolicyTransforms:
    """The cache's camera conventions and image size; normalisation with the dataset's own statistics."""
    return PolicyTransforms(
        cameras=cameras_from_cache_attrs(attrs),
        image_size=int(attrs.get("resolution", RESOLUTION)),
        state=Normalisation.from_dataset(stats, profile.state_key, columns.state),
        action=Normalisation.from_dataset(stats, profile.action_key, columns.action),
    )


def _joined_rows(cache: CacheReader, columns: DatasetColumns, root: Path) -> np.ndarray:
    """The rows to train on (those of finished shards), after checking that cache row n is dataset
    frame n (docs/design.md: the join is by global index)."""
    n = len(cache)
    if len(columns.index) != n or not np.array_equal(columns.index, np.arange(n)):
        raise CacheError(f"{cache.path} has {n} rows but {root} has {len(columns.index)} frames in another order")
    rows = cache.written_rows()
    if len(rows) == 0:
        raise CacheError(f"{cache.path} has no finished shard to train on")
    if not (
        np.array_equal(cache.episode_index[rows], columns.episode_index[rows])
        and np.array_equal(cache.frame_index[rows], columns.frame_index[rows])
    ):
        raise CacheError(f"the rows of {cache.path} are not the frames of {root} (episode or frame index differs)")
    return rows


def _batch_tensor(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised tensor; in a DataLoader worker, allocated in shared memory as torch's own
    collate does, so handing the batch to the main process copies nothing."""
    if torch.utils.data.get_worker_info() is None:
        return torch.empty(shape, dtype=dtype)
    numel = int(np.prod(shape))
    storage = torch.empty(0, dtype=dtype)._typed_storage()._new_shared(numel, device="cpu")
    return torch.empty(0, dtype=dtype).new(storage).resize_(shape)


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
    """Batches for global steps [start, stop): of each step's global batch, this rank's contiguous
    share, as `accum` micro-batches in order (distributed.Ranks.first_position)."""

    def __init__(self, rows: np.ndarray, batch_size: int, seed: int, start: int, stop: int, ranks: Ranks = ONE_RANK, accum: int = 1):
        self.rows, self.batch_size, self.seed, self.start, self.stop = rows, batch_size, seed, start, stop
        self.ranks, self.accum, self.micro = ranks, accum, ranks.share(batch_size, accum)

    def __len__(self) -> int:
        return max(0, self.stop - self.start) * self.accum

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start, self.stop):
            rows = batch_rows(self.rows, self.batch_size, self.seed, step)
            for a in range(self.accum):
                first = self.ranks.first_position(self.batch_size, self.accum, a)
                yield rows[first : first + self.micro].tolist()


def _worker_init(_: int) -> None:
    import numcodecs.blosc

    numcodecs.blosc.use_threads = False  # blosc's thread pool does not survive fork
    torch.set_num_threads(1)


def _as_batch(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return batch  # __getitems__ already returns the collated batch


def make_loader(
    dataset: CacheTrainingDataset,
    *,
    batch_size: int,
    seed: int,
    start: int,
    stop: int,
    workers: int,
    pin_memory: bool = False,
    ranks: Ranks = ONE_RANK,
    accum: int = 1,
) -> torch.utils.data.DataLoader:
    """Micro-batches of this rank for global steps [start, stop), `accum` of them a step."""
    return torch.utils.data.DataLoader(
        dataset,
        batch_sampler=StepBatches(dataset.rows, batch_size, seed, start, stop, ranks, accum),
        collate_fn=_as_batch,
        num_workers=workers,
        worker_init_fn=_worker_init if workers else None,
        pin_memory=pin_memory,
        prefetch_factor=2 if workers else None,
    )

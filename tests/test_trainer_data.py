"""The training data: cache rows joined with LeRobot's own reading of the same global indices; frames
decoded from video for a cache without rgb equal the stored ones; the fast row reader equals zarr;
the batch order is a function of (seed, step)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from support.trainer import synthetic_cache

from cache_schemas.format import open_cache
from cache_schemas.rows import CacheRows
from trainer.data import CacheTrainingDataset, batch_rows, make_loader
from trainer.text import ByteTokenizer

CHUNK = 4


@pytest.fixture(scope="module")
def data(trainer_cache):
    ds = CacheTrainingDataset(trainer_cache, chunk_size=CHUNK)
    ds.tokenizer = ByteTokenizer(24)
    return ds


@pytest.fixture(scope="module")
def lerobot(data):
    from lerobot.datasets import LeRobotDataset

    fps = data.spec.fps
    return LeRobotDataset(
        "local/dataset",
        root=data.dataset_root,
        download_videos=False,
        video_backend="pyav",
        delta_timestamps={"action": [k / fps for k in range(CHUNK)]},
    )


def test_spec_comes_from_the_cache_and_the_dataset(data):
    assert data.spec.cameras == ("front", "side")
    assert (data.spec.state_dim, data.spec.action_dim, data.spec.chunk_size, data.spec.image_size) == (8, 7, CHUNK, 224)
    assert len(data) == 12 and data.has_rgb


@pytest.mark.parametrize("index", [0, 3, 5, 6, 11])  # 5 and 11 end their episodes: the chunk is padded
def test_rows_join_lerobots_own_reading_of_the_same_index(data, lerobot, index):
    batch = data.__getitems__([index])
    item = lerobot[index]
    state, action = data.transforms.state, data.transforms.action
    want_state = (item["observation.state"].numpy() - state.mean) / (state.std + 1e-8)
    want_action = (item["action"].numpy() - action.mean) / (action.std + 1e-8)
    np.testing.assert_allclose(batch["state"][0].numpy(), want_state, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(batch["actions"][0].numpy(), want_action, rtol=1e-5, atol=1e-5)
    assert torch.equal(batch["action_is_pad"][0], item["action_is_pad"])
    tokens, mask = ByteTokenizer(24)([item["task"]])
    assert torch.equal(batch["tokens"][0], torch.from_numpy(tokens[0])) and torch.equal(batch["token_mask"][0], torch.from_numpy(mask[0]))
    cache = open_cache(data.cache_path)
    assert torch.equal(batch["rgb"][0], torch.from_numpy(cache.array("rgb")[index]))
    assert torch.equal(batch["targets"][0], torch.from_numpy(cache.array("targets")[index]))
    assert torch.equal(batch["K"][0], torch.from_numpy(cache.array("K")[index]))
    assert batch["targets"].dtype == torch.float16 and batch["rgb"].dtype == torch.uint8


def test_frames_decoded_from_video_equal_the_stored_ones(data, lerobot, tmp_path_factory, synthetic_dataset):
    no_rgb = CacheTrainingDataset(synthetic_cache(tmp_path_factory, synthetic_dataset, rgb=False), chunk_size=CHUNK)
    assert not no_rgb.has_rgb
    rows = [7, 0, 11, 4]  # unsorted, across both episodes
    decoded = no_rgb.__getitems__(rows)["rgb"]
    stored = data.__getitems__(rows)["rgb"]
    assert torch.equal(decoded, stored)  # same decoder, same conversion (cache_schemas.frames.convert_view)
    # Both are LeRobot's own frame of that index (the cache keeps the stored orientation, resized),
    # not a neighbouring one: the same decoder could be wrong for both.
    for k, row in enumerate(rows):
        for v, camera in enumerate(data.spec.cameras):
            expected = lerobot_frame(lerobot, row, camera)
            assert (decoded[k, v].int() - expected).abs().max() <= 1, (row, camera)
            neighbour = lerobot_frame(lerobot, row + 1 if row % 6 < 5 else row - 1, camera)
            assert (neighbour - expected).abs().float().mean() > 1.0  # the check can tell frames apart


def lerobot_frame(lerobot, row: int, camera: str) -> torch.Tensor:
    """(3, 224, 224) int of LeRobot's reading of `row`'s image, resized as the cache resizes."""
    from cache_schemas.camera import resize_rgb
    from cache_schemas.format import RESOLUTION

    image = (lerobot[row][f"observation.images.{camera}"] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    return torch.from_numpy(resize_rgb(image, RESOLUTION)).permute(2, 0, 1).int()


def test_fast_rows_equal_zarr(data):
    cache = open_cache(data.cache_path)
    for name in ("targets", "rgb"):
        rows = CacheRows(data.cache_path / name)
        assert rows.fast, f"the fast path did not take the {name} layout"
        pick = np.array([11, 0, 5, 5, 8])
        np.testing.assert_array_equal(rows.read(pick), cache.array(name)[:][pick])
        rows._layout = None  # the zarr fallback reads the same
        np.testing.assert_array_equal(rows.read(pick), cache.array(name)[:][pick])


def test_batch_order_is_a_function_of_seed_and_step(data):
    rows = np.arange(100)
    epoch = np.concatenate([batch_rows(rows, 10, seed=3, step=s) for s in range(10)])
    assert sorted(epoch.tolist()) == list(range(100))  # one epoch covers every row once
    assert np.array_equal(batch_rows(rows, 10, seed=3, step=4), batch_rows(rows, 10, seed=3, step=4))
    assert not np.array_equal(batch_rows(rows, 10, seed=3, step=4), batch_rows(rows, 10, seed=4, step=4))
    assert len(batch_rows(np.arange(3), 8, seed=0, step=0)) == 8  # a cache smaller than a batch repeats


def test_loader_workers_deliver_the_same_batches(data):
    a = [b["index"] for b in make_loader(data, batch_size=4, seed=1, start=2, stop=5, workers=0)]
    b = [b["index"] for b in make_loader(data, batch_size=4, seed=1, start=2, stop=5, workers=1)]
    assert len(a) == 3 and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_the_trainer_imports_neither_the_pipeline_nor_a_teacher():
    """docs/design.md: both sides speak only through cache_schemas."""
    import subprocess
    import sys

    code = (
        "import sys, trainer.cli, trainer.train, trainer.policies.small, trainer.policies.pi0, trainer.video_frames\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('pipeline', 'teacher'))\n"
        "assert not bad, bad\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]

"""Train-serve parity: an observation built from a LeRobot dataset's own frame (its stored image
turned back into the upright pinhole view, its K, camera-to-world, state and task), packed as a
request, decoded by the server and run through the loaded policy's input transforms, gives the
model inputs of the training batch of the same index (rgb, state, tokens exactly; K and c2w to
1e-5), and the same actions as the policy on that training batch with the same noise.

Two datasets: the synthetic scene stored rotated 180 degrees (so the server must flip the pinhole
view as the cache build did, and update K and pose), and frames recorded in the real LIBERO
simulator (stored upright)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from support.serving import lerobot_dataset, observation_from_frame, train_tiny
from support.trainer import synthetic_cache

from serving import codec, protocol
from serving.server import PolicyServer, ServerConfig
from trainer.data import CacheTrainingDataset
from trainer.inference import load_policy, noise_from_seed

MODEL_KEYS = ("rgb", "K", "c2w", "valid", "state", "tokens", "token_mask")


@pytest.fixture(scope="module", params=["synthetic_rot180", "libero"])
def trained(request, tmp_path_factory, synthetic_dataset):
    if request.param == "libero":
        cache = request.getfixturevalue("libero_cache")
    else:
        cache = synthetic_cache(tmp_path_factory, synthetic_dataset)
    run_dir = train_tiny(cache, tmp_path_factory.mktemp(f"run_{request.param}") / "run")
    policy = load_policy(run_dir, "cpu")
    data = CacheTrainingDataset(cache, chunk_size=policy.metadata["action_horizon"])
    data.tokenizer = policy.model.tokenizer
    ends = np.flatnonzero(np.diff(data.episode_index)) + 1  # first rows of episodes after the first
    rows = sorted({0, 1, int(ends[0]) - 1, int(ends[0]), len(data) - 1})  # both episodes, their edges
    return policy, data, rows


def _served_inputs(policy, data, row: int, seed: int):
    item = lerobot_dataset(data.dataset_root)[row]
    wire = codec.packb(protocol.encode_observation(observation_from_frame(item, data.attrs), noise_seed=seed))
    observation, got_seed = PolicyServer(policy, ServerConfig()).decode(wire)  # the server's own decoding
    assert got_seed == seed
    return observation, policy.model_inputs([observation])


@pytest.mark.slow
def test_served_observation_gives_the_training_batch(trained):
    policy, data, rows = trained
    for row in rows:
        batch = data.__getitems__([row])
        _, served = _served_inputs(policy, data, row, seed=row)
        for key in ("rgb", "state", "tokens", "token_mask", "valid"):
            assert served[key].dtype == batch[key].dtype, key
            assert torch.equal(served[key], batch[key]), f"{key} differs at row {row}"
        for key in ("K", "c2w"):
            np.testing.assert_allclose(served[key].numpy(), batch[key].numpy(), atol=1e-5, rtol=0, err_msg=f"{key} at row {row}")
        # State normalised with the dataset's own statistics (read here from meta/stats.json).
        stats = json.loads((data.dataset_root / "meta" / "stats.json").read_text())["observation.state"]
        raw = lerobot_dataset(data.dataset_root)[row]["observation.state"].numpy()
        np.testing.assert_allclose(
            served["state"][0].numpy(), (raw - np.array(stats["mean"])) / (np.array(stats["std"]) + 1e-8), atol=1e-4, rtol=1e-5
        )


@pytest.mark.slow
def test_served_actions_are_the_policy_on_the_training_batch(trained):
    policy, data, rows = trained
    horizon, action_dim = policy.metadata["action_horizon"], policy.metadata["action_dim"]
    for row in rows:
        batch = {k: v for k, v in data.__getitems__([row]).items() if k in MODEL_KEYS}
        normalised = policy.model.predict_action_chunk(batch, noise=noise_from_seed(7 + row, horizon, action_dim)[None])[0].numpy()
        stats = data.transforms.action  # the training side's statistics: back to the dataset's units
        want = normalised * (stats.std + 1e-8) + stats.mean
        observation, _ = _served_inputs(policy, data, row, seed=7 + row)
        got = policy.infer(observation, noise_seed=7 + row)["actions"]
        assert got.shape == (horizon, action_dim) and got.dtype == np.float32
        np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    # The policy file carries the dataset's own statistics.
    for served, trained_with in ((policy.transforms.state, data.transforms.state), (policy.transforms.action, data.transforms.action)):
        np.testing.assert_array_equal(served.mean, trained_with.mean)
        np.testing.assert_array_equal(served.std, trained_with.std)

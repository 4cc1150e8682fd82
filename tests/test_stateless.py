"""A policy trained with `stateless` is given a zero state, in the training batch and when served
from its policy file, with the images and cameras as they were; so what it does cannot depend on
the state, and must come from what the cameras show. The blind control keeps the state whatever
the recipe says: it is the strongest policy that does not look."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from support.serving import lerobot_dataset, observation_from_frame
from support.trainer import TINY_RECIPE, run, synthetic_cache, tiny_recipe

from trainer.data import CacheTrainingDataset
from trainer.inference import load_policy
from trainer.policy_file import read_policy_file


@pytest.mark.slow
def test_a_stateless_policy_is_given_zeros_for_its_state_in_training_and_when_served(tmp_path_factory, synthetic_dataset) -> None:
    cache = synthetic_cache(tmp_path_factory, synthetic_dataset)
    rows = [0, 1, 5]
    data, stateless = CacheTrainingDataset(cache, chunk_size=4), CacheTrainingDataset(cache, chunk_size=4, stateless=True)
    for d in (data, stateless):  # the synthetic state is constant, so zero once normalised: give it a value
        d.state = d.state + np.arange(1, d.state.shape[1] + 1, dtype=np.float32)
    with_state, without = data.__getitems__(rows), stateless.__getitems__(rows)
    assert bool((without["state"] == 0).all()) and not bool((with_state["state"] == 0).all())
    for key in ("rgb", "K", "c2w", "valid", "actions"):
        assert torch.equal(without[key], with_state[key]), key

    out = tmp_path_factory.mktemp("stateless") / "run"
    assert run(cache, out, tiny_recipe(stage1_steps=1, stage2_steps=1, stateless=True)).finished
    assert read_policy_file(out).metadata["recipe"]["stateless"] is True  # the switch travels in the policy file
    policy = load_policy(out, "cpu")
    obs = observation_from_frame(lerobot_dataset(data.dataset_root)[0], data.attrs)
    act = lambda o: policy.infer(o, noise_seed=3)["actions"]  # noqa: E731
    moved = dataclasses.replace(obs, state=obs.state + 1.0)
    np.testing.assert_array_equal(act(obs), act(moved))
    # The output is no constant: the images move it, and the state would, were it given.
    rng = np.random.default_rng(0)
    other = dataclasses.replace(obs, images={c: rng.integers(0, 256, im.shape, dtype=np.uint8) for c, im in obs.images.items()})
    assert not np.array_equal(act(obs), act(other))
    policy.transforms = dataclasses.replace(policy.transforms, stateless=False)
    assert not np.array_equal(act(obs), act(moved))


def test_the_blind_variant_of_a_stateless_recipe_keeps_the_state() -> None:
    from experiment.spec import Variant
    from experiment.variants import variant_recipe
    from trainer.recipe import recipe_from_dict

    stateless = {**TINY_RECIPE, "stateless": True}
    assert recipe_from_dict(variant_recipe(stateless, Variant("full"))).stateless
    assert recipe_from_dict(variant_recipe(stateless, Variant("baseline"))).stateless
    blind = recipe_from_dict(variant_recipe(stateless, Variant("blind")))
    assert blind.blind and not blind.stateless

"""The blind control: a policy trained with `blind` (the experiment's `blind` variant: the baseline
with it) sees one mid-grey constant for every image, in the training batch and when served from its
policy file, with K and pose as they were; so what it does cannot depend on what the cameras show."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from support.serving import lerobot_dataset, observation_from_frame
from support.trainer import TINY_RECIPE, run, synthetic_cache, tiny_recipe

from trainer.data import CacheTrainingDataset
from trainer.inference import load_policy
from trainer.policy_file import read_policy_file


@pytest.fixture(scope="module")
def blind_run(tmp_path_factory, synthetic_dataset):
    cache = synthetic_cache(tmp_path_factory, synthetic_dataset)
    out = tmp_path_factory.mktemp("blind") / "run"
    assert run(cache, out, tiny_recipe(stage1_steps=1, stage2_steps=1, blind=True)).finished
    return cache, out


@pytest.mark.slow
def test_the_training_batch_of_a_blind_run_is_grey_with_true_cameras(blind_run) -> None:
    cache, _ = blind_run
    rows = [0, 1, 5]
    seen = CacheTrainingDataset(cache, chunk_size=4).__getitems__(rows)
    blind = CacheTrainingDataset(cache, chunk_size=4, blind=True).__getitems__(rows)
    assert blind["rgb"].shape == seen["rgb"].shape and blind["rgb"].dtype == torch.uint8 and bool((blind["rgb"] == 128).all())
    assert not bool((seen["rgb"] == 128).all())
    for key in ("K", "c2w", "valid", "state"):
        assert torch.equal(blind[key], seen[key]), key


@pytest.mark.slow
def test_a_served_blind_policy_acts_the_same_whatever_its_images(blind_run) -> None:
    cache, run_dir = blind_run
    assert read_policy_file(run_dir).metadata["recipe"]["blind"] is True  # the switch travels in the policy file
    policy = load_policy(run_dir, "cpu")
    assert policy.transforms.blind
    data = CacheTrainingDataset(cache, chunk_size=4)
    obs = observation_from_frame(lerobot_dataset(data.dataset_root)[0], data.attrs)
    rng = np.random.default_rng(0)
    other = dataclasses.replace(obs, images={c: rng.integers(0, 256, im.shape, dtype=np.uint8) for c, im in obs.images.items()})
    act = lambda o: policy.infer(o, noise_seed=3)["actions"]  # noqa: E731
    np.testing.assert_array_equal(act(obs), act(other))
    inputs = policy.model_inputs([other])
    assert bool((inputs["rgb"] == 128).all())
    seeing = dataclasses.replace(policy.transforms, blind=False)  # the same weights, shown the images
    for key in ("K", "c2w", "state"):
        assert torch.equal(inputs[key], seeing.inputs([other])[key]), key
    # The output is no constant: the state moves it, and the images would, were they shown.
    assert not np.array_equal(act(obs), act(dataclasses.replace(obs, state=obs.state + 1.0)))
    policy.transforms = seeing
    assert not np.array_equal(act(obs), act(other))


def test_the_blind_variant_is_the_baseline_with_blind_images() -> None:
    from experiment.plan import _train_step
    from experiment.spec import Variant
    from experiment.step_inputs import AlignInputs
    from experiment.steps import ExperimentStep
    from experiment.variants import baseline, variant_recipe
    from trainer.recipe import recipe_from_dict

    blind = variant_recipe(TINY_RECIPE, Variant("blind"))
    assert blind == {**baseline(TINY_RECIPE), "blind": True, "stateless": False} and recipe_from_dict(blind).blind
    cache = ExperimentStep("pi3x", AlignInputs(teacher_cache="t", gt_cache="g", method="median"))
    keyed = {
        name: _train_step(name, 0, recipe, cache, (), Path("dataset")).inputs.recipe
        for name, recipe in (("blind", blind), ("baseline", baseline(TINY_RECIPE)))
    }
    # Blind is keyed; a run that is not keeps the key it had before the switch existed.
    assert keyed["blind"]["blind"] is True and "blind" not in keyed["baseline"]


@pytest.mark.slow
def test_a_checkpoint_saved_before_the_switch_resumes_as_a_seeing_run(blind_run, tmp_path) -> None:
    """A checkpoint whose recipe has no `blind` (saved before the switch existed) reads as not
    blind: resuming it with a seeing recipe goes on, with a blind one is refused."""
    import json
    import shutil

    from cache_schemas.errors import G3VLAError
    from trainer.recipe import recipe_from_dict
    from trainer.train import TrainRunConfig, resume_point

    cache, run_dir = blind_run
    out = shutil.copytree(run_dir, tmp_path / "run")
    states = list(out.glob("**/state.json"))
    assert states
    for path in states:
        state = json.loads(path.read_text())
        del state["recipe"]["blind"]
        path.write_text(json.dumps(state))
    data = CacheTrainingDataset(cache, chunk_size=4)
    seeing = recipe_from_dict(tiny_recipe(stage1_steps=1, stage2_steps=1))
    assert resume_point(TrainRunConfig(cache=cache, out=out, recipe=seeing, resume=True), data).checkpoint is not None
    with pytest.raises(G3VLAError, match="differs in blind"):
        resume_point(TrainRunConfig(cache=cache, out=out, recipe=dataclasses.replace(seeing, blind=True), resume=True), data)

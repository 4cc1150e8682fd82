"""A policy file (trainer/policy_file.py) from a training checkpoint, so a run can be evaluated at
an intermediate step: the checkpoint's weights in the policy the recipe builds, with the metadata
the trainer writes for its final policy."""

from __future__ import annotations

from pathlib import Path

from trainer.checkpoint import load_weights
from trainer.data import CacheTrainingDataset
from trainer.policies import build_policy
from trainer.policy_file import policy_metadata, write_policy_file
from trainer.recipe import Recipe


def write_checkpoint_policy(checkpoint: Path, cache: Path, dataset: Path | None, recipe: Recipe, out: Path) -> Path:
    """Write `out` (a policy.safetensors) from the checkpoint folder `checkpoint` of a run of `recipe` on `cache`."""
    data = CacheTrainingDataset(cache, chunk_size=recipe.chunk_size, dataset_root=dataset)
    policy = build_policy(recipe, data.spec)
    data.tokenizer = policy.tokenizer
    load_weights(policy, checkpoint)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_policy_file(out, policy.inference_state_dict(), policy_metadata(recipe, data, policy))
    return out

"""Helpers of the trainer tests: caches built once per session from the
synthetic LeRobot dataset, a tiny recipe, and a one-call training run."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

from cache_schemas.camera import ImageTransform
from support.builds import build_cache

_BUILT: dict[tuple, Path] = {}

# Small enough for a few seconds per run on 2 CPU cores; the structure is the real one.
TINY_RECIPE = {
    "name": "tiny_test",
    "policy": "small",
    "seed": 0,
    "batch_size": 4,
    "chunk_size": 4,
    "num_views": 2,
    "workers": 0,
    "precision": "bf16",
    "peak_lr": 3e-3,
    "end_lr": 3e-4,
    "log_every": 1,
    "checkpoint_every": 2,
    "stages": [
        {"name": "geometry", "steps": 3, "warmup": 1, "lambda_act": 0.1, "lambda_distill": 1.0, "train": "geometry"},
        {"name": "all", "steps": 3, "warmup": 1, "lambda_act": 1.0, "lambda_distill": 0.05, "train": "all"},
    ],
    "geometry": {"heads": 2, "mlp_ratio": 0.0, "layerscale": 0.01},
    "point_head": {"width": 32, "depth": 2, "heads": 2, "channels": [16, 8, 8]},
    "small": {
        "width": 32,
        "depth": 1,
        "heads": 2,
        "prefix_depth": 1,
        "expert_width": 32,
        "expert_depth": 1,
        "expert_heads": 2,
        "text_length": 24,
    },
}


def tiny_recipe(**changes) -> dict:
    """TINY_RECIPE with top-level keys replaced; `stage1_steps` / `stage2_steps` set the stages."""
    recipe = copy.deepcopy(TINY_RECIPE)
    for i, key in enumerate(("stage1_steps", "stage2_steps")):
        if key in changes:
            recipe["stages"][i]["steps"] = changes.pop(key)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(recipe.get(key), dict):
            recipe[key].update(value)
        else:
            recipe[key] = value
    return recipe


def synthetic_cache(tmp_path_factory, synthetic_dataset, *, rgb: bool = True, episodes: int = 2, frames: int = 6) -> Path:
    """A sim_depth cache of the synthetic dataset (stored rot180), built once per session."""
    key = (rgb, episodes, frames)
    if key not in _BUILT:
        root, profile = synthetic_dataset(ImageTransform.ROT180, episodes=episodes, frames=frames)
        out = tmp_path_factory.mktemp("trainer_cache") / ("cache" if rgb else "cache_norgb")
        build_cache(root, out, profile, with_rgb=rgb)
        _BUILT[key] = out
    return _BUILT[key]


def copy_cache(cache: Path, dest: Path) -> Path:
    shutil.copytree(cache, dest)
    return dest


def set_cache_attrs(cache: Path, **dataset_changes) -> None:
    """Rewrite the `dataset` entries of a cache's root attributes (e.g. root=...)."""
    import zarr

    group = zarr.open_group(zarr.storage.LocalStore(cache), mode="r+", zarr_format=3)
    attrs = dict(group.attrs["g3vla_cache"])
    attrs["dataset"] = {**attrs["dataset"], **dataset_changes}
    group.attrs["g3vla_cache"] = attrs


def run(cache: Path, out: Path, recipe: dict, **kw):
    """trainer.train.train on `cache` with a recipe dict; returns its RunResult."""
    from trainer.recipe import recipe_from_dict
    from trainer.train import TrainRunConfig, train

    return train(TrainRunConfig(cache=cache, out=out, recipe=recipe_from_dict(recipe), progress=False, threads=kw.pop("threads", 1), **kw))


def write_recipe(path: Path, recipe: dict) -> Path:
    path.write_text(json.dumps(recipe))
    return path

"""The ablation's variants as plain functions on the recipe dict (trainer/recipes/*.json), and the
cache each one trains on. `trainer.recipe.recipe_from_dict` validates what they return.

    full          the recipe as it is
    no_ray        geometry.ray_embedding false
    no_prope      geometry.prope false (the cross-view layer keeps its patch RoPE)
    one_stage     one stage training all parameters for the sum of the stages' steps, with the last
                  stage's lambdas and warmup: the curriculum's budget without the curriculum
    baseline      no geometric module (geometry.enabled false), lambda_distill 0, one stage training
                  all parameters for the same total steps: the paper's pi0 row
    blind         the baseline with every image a mid-grey constant in training and when served
                  (`blind`, trainer/transforms.py; K and pose kept): what the state and the prompt
                  alone achieve, the control every claim about vision needs; it keeps the state
                  whatever the recipe's `stateless` says, so it is the strongest policy that does
                  not look
    pi3x          the full recipe on a cache of pi3X targets (spec: pi3x_checkpoint)
    pi3x_aligned  the full recipe on the pi3X cache with its log depth shifted, per frame and camera,
                  to the simulator depth's median (`g3vla-cache align`, diagnostics/align.py)

A spec's own variant `{"name": ..., "like": BUILT_IN, "overrides": {...}, "record": {...}}` is the
built-in `like`'s recipe (default: the recipe as it is) deep-merged with its patch, trained on data
recorded with `record`'s changes to data.record.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

from cache_schemas.errors import G3VLAError
from experiment.spec import Variant

Recipe = dict[str, Any]

# Which cache a variant trains on: the spec's own, or one made from pi3X targets.
MAIN, PI3X, PI3X_ALIGNED = "main", "pi3x", "pi3x_aligned"


def deep_merge(base: dict[str, Any], patch: dict[str, Any]) -> dict[str, Any]:
    """`base` with `patch` applied: objects merge key by key, anything else (lists too) replaces."""
    out = copy.deepcopy(base)
    for key, value in patch.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def full(recipe: Recipe) -> Recipe:
    return copy.deepcopy(recipe)


def no_ray(recipe: Recipe) -> Recipe:
    return deep_merge(recipe, {"geometry": {"ray_embedding": False}})


def no_prope(recipe: Recipe) -> Recipe:
    return deep_merge(recipe, {"geometry": {"prope": False}})


def one_stage(recipe: Recipe) -> Recipe:
    last = recipe["stages"][-1]
    return deep_merge(recipe, {"stages": [{**last, "train": "all", "steps": total_steps(recipe)}]})


def baseline(recipe: Recipe) -> Recipe:
    last = recipe["stages"][-1]
    stage = {**last, "name": "all", "train": "all", "steps": total_steps(recipe), "lambda_distill": 0.0}
    return deep_merge(recipe, {"geometry": {"enabled": False}, "stages": [stage]})


def blind(recipe: Recipe) -> Recipe:
    return deep_merge(baseline(recipe), {"blind": True, "stateless": False})


def total_steps(recipe: Recipe) -> int:
    return sum(int(s["steps"]) for s in recipe["stages"])


BUILT_IN: dict[str, tuple[Callable[[Recipe], Recipe], str]] = {
    "full": (full, MAIN),
    "no_ray": (no_ray, MAIN),
    "no_prope": (no_prope, MAIN),
    "one_stage": (one_stage, MAIN),
    "baseline": (baseline, MAIN),
    "blind": (blind, MAIN),
    PI3X: (full, PI3X),
    PI3X_ALIGNED: (full, PI3X_ALIGNED),
}


def variant_recipe(recipe: Recipe, variant: Variant) -> Recipe:
    """The recipe dict `variant` trains with."""
    if variant.built_in:
        return _built_in(variant.name)[0](recipe)
    start = recipe if variant.like is None else _built_in(variant.like)[0](recipe)
    return deep_merge(start, variant.overrides or {})


def variant_cache(variant: Variant) -> str:
    """MAIN, PI3X or PI3X_ALIGNED: the cache `variant` trains on."""
    if variant.built_in:
        return _built_in(variant.name)[1]
    return MAIN if variant.like is None else _built_in(variant.like)[1]


def is_baseline(variant: Variant) -> bool:
    """The variant is the baseline, or a spec's own variant like it (the baseline of its data)."""
    return variant.name == "baseline" or variant.like == "baseline"


def _built_in(name: str) -> tuple[Callable[[Recipe], Recipe], str]:
    if name not in BUILT_IN:
        raise G3VLAError(
            f'unknown variant {name!r} (built in: {", ".join(BUILT_IN)}; or define it in the spec as {{"name": ..., "overrides": {{...}}}})'
        )
    return BUILT_IN[name]

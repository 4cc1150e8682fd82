"""The micro experiment (LIBERO tiny: a recording of 2 x 5 steps, a tiny recipe, 1 trial per
variant) and its plan's step keys, for the tests of what changes a step's key."""

from __future__ import annotations

import json
from pathlib import Path

from support.cli import REPO


def micro_recipe() -> dict:
    """trainer/recipes/small_cpu.json shrunk to seconds: tiny sizes, 3 + 3 steps, checkpoints at the stage ends."""
    recipe = json.loads((REPO / "trainer/recipes/small_cpu.json").read_text())
    recipe.update(name="micro", batch_size=2, chunk_size=4, log_every=1, checkpoint_every=1000)
    recipe["stages"][0].update(steps=3, warmup=1)
    recipe["stages"][1].update(steps=3, warmup=1)
    recipe["geometry"].update(heads=2)
    recipe["point_head"] = {"width": 32, "depth": 1, "heads": 2, "mlp_ratio": 4.0, "layerscale": 0.01, "channels": [16, 8, 8]}
    recipe["small"] = {
        "width": 32,
        "depth": 1,
        "heads": 2,
        "prefix_depth": 1,
        "expert_width": 32,
        "expert_depth": 1,
        "expert_heads": 2,
        "text_length": 24,
        "patch": 14,
    }
    return recipe


def micro_spec(**changes) -> dict:
    spec = {
        "name": "micro",
        "data": {
            "record": {
                "tasks": ["libero_object:0"],
                "episodes_per_task": 2,
                "placements": "fresh",
                "keep": "all",
                "max_steps": 5,
                "workers": 1,
            }
        },
        "cache": {"teacher": "sim_depth", "shard_size": 8, "executor": "serial"},
        "recipe": "recipe.json",  # beside the spec
        "variants": ["full", "baseline"],
        "seeds": 1,
        "evaluation": {"trials_per_task": 1, "clients": 1, "max_steps": 5, "videos_per_task": 0},
    }
    spec.update(changes)
    return spec


# The plan's keys, without running a step: each input of a step, changed alone, gives that step and
# every step after it new keys (so new folders, never a reused run), and the steps before it the same
# ones. The evaluation's tasks are given, so a recording's tasks reach the evaluation only through the steps.
STEP_KINDS = ("record", "cache", "train", "eval")


def planned_steps(folder: Path, *edits) -> dict[tuple[str, str], str]:
    """The micro experiment's planned steps, (kind, name) -> key, its spec and recipe changed by
    each `edit(spec, recipe)` in turn; written to `folder` (a later call there rewrites them)."""
    from experiment.plan import plan_experiment
    from experiment.spec import load_spec

    spec, recipe = micro_spec(), micro_recipe()
    spec["evaluation"]["tasks"] = ["libero_object:0"]
    for edit in edits:
        edit(spec, recipe)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "recipe.json").write_text(json.dumps(recipe))
    (folder / "micro.json").write_text(json.dumps(spec))
    plan = plan_experiment(load_spec(folder / "micro.json"), folder / "out")
    return {(s.kind, s.name): s.key for s in plan.steps.values()}


def planned_keys(folder: Path, *edits) -> dict[str, set[str]]:
    """planned_steps' keys by step kind."""
    steps = planned_steps(folder, *edits)
    return {kind: {key for (k, _), key in steps.items() if k == kind} for kind in STEP_KINDS}


def assert_new_from(first: str, before: dict[str, set[str]], after: dict[str, set[str]]) -> None:
    """The steps before kind `first` kept their keys; every step of `first` and after it has a new one."""
    k = STEP_KINDS.index(first)
    for kind in STEP_KINDS[:k]:
        assert after[kind] == before[kind], f"the {kind} steps changed"
    for kind in STEP_KINDS[k:]:
        assert after[kind] and after[kind].isdisjoint(before[kind]), f"a {kind} step kept its key: it would be reused"


def record_change(**changes):
    return lambda spec, recipe: spec["data"]["record"].update(changes)


def cache_change(**changes):
    return lambda spec, recipe: spec["cache"].update(changes)


def evaluation_change(**changes):
    return lambda spec, recipe: spec["evaluation"].update(changes)


def spec_change(**changes):
    return lambda spec, recipe: spec.update(changes)

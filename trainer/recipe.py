"""Recipes: every hyperparameter of a run as one data file (JSON), e.g. trainer/recipes/paper.json.

A recipe names the policy, the data settings, the optimiser, the learning rate and the stages of
the curriculum (curriculum.py), plus the sizes of the geometric module, point head and policy.
The dataclasses below are its schema (cache_schemas/validation.py): unknown keys, loose types
and values out of range are one-line errors, so a typo cannot silently fall back to a default. Command-line switches
(`--stage1-steps`, `--no-ray`, ...) produce a modified copy (`with_overrides`); the recipe a run
used is saved beside its checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field

from cache_schemas.errors import G3VLAError, read_json_file
from cache_schemas.format import RESOLUTION
from cache_schemas.validation import Fraction, NonNegative, NonNegativeFloat, Positive, PositiveFloat, parse, schema
from trainer.fusion import GeometryConfig
from trainer.point_head import PointHeadConfig
from trainer.policies.pi0 import PI0Options
from trainer.policies.small import SmallConfig

RECIPES = Path(__file__).parent / "recipes"
DEFAULT_RECIPE = {"small": RECIPES / "small_cpu.json", "pi0": RECIPES / "paper.json"}
# Keys that change how a run goes, not what it computes (loader workers, logging, checkpoint
# spacing, and accumulation, which computes the same global batch up to float order): a run resumes
# under other values of them, and an experiment that changes them keeps its runs.
RUN_ONLY_RECIPE_KEYS = ("workers", "log_every", "checkpoint_every", "grad_accum")


@schema
@dataclass(frozen=True)
class Stage:
    name: str
    steps: NonNegative
    warmup: NonNegative
    lambda_act: NonNegativeFloat
    lambda_distill: NonNegativeFloat
    # "geometry": only ray embedding, fusion (with PRoPE) and point head; "all": everything
    train: Literal["geometry", "all"]


@schema
@dataclass(frozen=True)
class Recipe:
    name: str
    policy: Literal["small", "pi0"]
    stages: Annotated[tuple[Stage, ...], Field(min_length=1)]
    seed: NonNegative = 0
    batch_size: Positive = 32  # the global batch, over all ranks and accumulation steps
    grad_accum: Positive = 1  # micro-steps per optimiser step, so fewer devices reach the global batch
    chunk_size: Positive = 50
    num_views: Positive | None = None  # None: as many as the cache has
    workers: NonNegative = 2
    precision: Literal["bf16", "fp32"] = "bf16"  # bf16: autocast where the device supports it, else float32
    peak_lr: PositiveFloat = 2.5e-5
    end_lr: NonNegativeFloat = 2.5e-6
    betas: tuple[Fraction, Fraction] = (0.9, 0.95)
    eps: PositiveFloat = 1e-8
    weight_decay: NonNegativeFloat = 1e-10
    grad_clip: PositiveFloat = 1.0
    # Random image shift of up to this many pixels, K moved with it (augment.py); a whole image or more
    # would leave no pixel of it.
    augment_shift: Annotated[int, Field(ge=0, lt=RESOLUTION)] = 0
    # Every image the policy sees is one mid-grey constant, in training and when served (the policy
    # file holds the recipe; trainer/transforms.py), K and pose kept: the blind control, what the
    # state and the prompt alone achieve.
    blind: bool = False
    # The state the policy is given is zeros, in training and when served (as `blind`): where the
    # arm is and whether it holds something must then be read from the images. A policy imitating
    # scripted reaches from its state can learn to continue the arm's motion instead of looking where
    # the object is (the copycat shortcut); a policy without it has no such shortcut.
    stateless: bool = False
    log_every: Positive = 10
    checkpoint_every: Positive = 1000
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    point_head: PointHeadConfig = field(default_factory=PointHeadConfig)
    small: SmallConfig = field(default_factory=SmallConfig)
    pi0: PI0Options = field(default_factory=PI0Options)

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["pi0"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in d["pi0"].items()}
        return json.loads(json.dumps(d))  # tuples -> lists, as in the file


def recipe_from_dict(data: dict, where: str = "recipe") -> Recipe:
    recipe = parse(Recipe, data, where)
    check_recipe(recipe, where)
    return recipe


def load_recipe(path: Path) -> Recipe:
    return recipe_from_dict(read_json_file(path, "recipe"), str(path))


def check_recipe(recipe: Recipe, where: str) -> None:
    """What the schema cannot say field by field: a run trains at least one step."""
    if sum(s.steps for s in recipe.stages) < 1:
        raise G3VLAError(f"{where}: the stages train 0 steps in all; a run needs at least 1")


def with_overrides(
    recipe: Recipe,
    *,
    policy: str | None = None,
    stage1_steps: int | None = None,
    stage2_steps: int | None = None,
    no_ray: bool = False,
    no_prope: bool = False,
    one_stage: bool = False,
    batch_size: int | None = None,
    grad_accum: int | None = None,
    workers: int | None = None,
    seed: int | None = None,
    pretrained: Path | None = None,
) -> Recipe:
    """The recipe as the command line changes it. `--one-stage` drops the geometry-only stage: the
    run is the last stage alone (all parameters from the start) for the steps of all stages, so the
    ablation trains as long as the curriculum it is compared with."""
    stages = list(recipe.stages)
    for i, steps in ((0, stage1_steps), (1, stage2_steps)):
        if steps is not None:
            if i >= len(stages):
                raise G3VLAError(f"recipe '{recipe.name}' has no stage {i + 1}")
            stages[i] = dataclasses.replace(stages[i], steps=steps)
    if one_stage:
        stages = [dataclasses.replace(stages[-1], steps=sum(s.steps for s in stages))]
    geometry = dataclasses.replace(
        recipe.geometry, ray_embedding=recipe.geometry.ray_embedding and not no_ray, prope=recipe.geometry.prope and not no_prope
    )
    pi0 = dataclasses.replace(recipe.pi0, pretrained=pretrained) if pretrained is not None else recipe.pi0
    out = dataclasses.replace(
        recipe,
        policy=policy or recipe.policy,
        stages=tuple(stages),
        geometry=geometry,
        pi0=pi0,
        batch_size=batch_size or recipe.batch_size,
        grad_accum=grad_accum or recipe.grad_accum,
        workers=recipe.workers if workers is None else workers,
        seed=recipe.seed if seed is None else seed,
    )
    return recipe_from_dict(out.as_dict(), f"recipe '{recipe.name}'")  # the overrides are checked as the file is

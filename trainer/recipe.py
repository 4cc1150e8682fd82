"""Recipes: every hyperparameter of a run as one data file (JSON), e.g. trainer/recipes/paper.json.

A recipe names the policy, the data settings, the optimiser, the learning rate and the stages of
the curriculum (curriculum.py), plus the sizes of the geometric module, point head and policy.
Unknown keys are errors, so a typo cannot silently fall back to a default. Command-line switches
(`--stage1-steps`, `--no-ray`, ...) produce a modified copy (`with_overrides`); the recipe a run
used is saved beside its checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cache_schemas.errors import G3VLAError, read_json_file
from trainer.fusion import GeometryConfig
from trainer.point_head import PointHeadConfig
from trainer.policies.pi0 import PI0Options, ReducedSize
from trainer.policies.small import STEMS, SmallConfig

RECIPES = Path(__file__).parent / "recipes"
DEFAULT_RECIPE = {"small": RECIPES / "small_cpu.json", "pi0": RECIPES / "paper.json"}
TRAINABLE = ("geometry", "all")


@dataclass(frozen=True)
class Stage:
    name: str
    steps: int
    warmup: int
    lambda_act: float
    lambda_distill: float
    train: str  # "geometry": only ray embedding, fusion (with PRoPE) and point head; "all": everything


@dataclass(frozen=True)
class Recipe:
    name: str
    policy: str
    stages: tuple[Stage, ...]
    seed: int = 0
    batch_size: int = 32
    chunk_size: int = 50
    num_views: int | None = None  # None: as many as the cache has
    workers: int = 2
    precision: str = "bf16"  # autocast dtype where the device supports it, else float32
    peak_lr: float = 2.5e-5
    end_lr: float = 2.5e-6
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    weight_decay: float = 1e-10
    grad_clip: float = 1.0
    augment_shift: int = 0  # random image shift of up to this many pixels, K moved with it (augment.py)
    log_every: int = 10
    checkpoint_every: int = 1000
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    point_head: PointHeadConfig = field(default_factory=PointHeadConfig)
    small: SmallConfig = field(default_factory=SmallConfig)
    pi0: PI0Options = field(default_factory=PI0Options)

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["pi0"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in d["pi0"].items()}
        return json.loads(json.dumps(d))  # tuples -> lists, as in the file


def _build(cls, data: Any, where: str):
    if not isinstance(data, dict):
        raise G3VLAError(f"{where}: expected an object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise G3VLAError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(fields)})")
    kwargs = {}
    for name, value in data.items():
        sub = {"geometry": GeometryConfig, "point_head": PointHeadConfig, "small": SmallConfig, "pi0": PI0Options, "reduced": ReducedSize}.get(name)
        if sub is not None and value is not None:
            value = _build(sub, value, f"{where}.{name}")
        elif name == "stages":
            value = tuple(_build(Stage, s, f"{where}.stages[{i}]") for i, s in enumerate(value))
        elif name == "pretrained" and value is not None:
            value = Path(value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise G3VLAError(f"{where}: {exc}") from None


def recipe_from_dict(data: dict, where: str = "recipe") -> Recipe:
    recipe = _build(Recipe, data, where)
    check_recipe(recipe, where)
    return recipe


def load_recipe(path: Path) -> Recipe:
    return recipe_from_dict(read_json_file(path, "recipe"), str(path))


def check_recipe(recipe: Recipe, where: str) -> None:
    if recipe.policy not in DEFAULT_RECIPE:
        raise G3VLAError(f"{where}: unknown policy '{recipe.policy}' (known: {', '.join(DEFAULT_RECIPE)})")
    if not recipe.stages:
        raise G3VLAError(f"{where}: no stages")
    for s in recipe.stages:
        if s.train not in TRAINABLE:
            raise G3VLAError(f"{where}: stage '{s.name}' trains '{s.train}'; expected one of {', '.join(TRAINABLE)}")
        if s.steps < 0 or s.warmup < 0:
            raise G3VLAError(f"{where}: stage '{s.name}' has negative steps or warmup")
    if recipe.batch_size < 1:
        raise G3VLAError(f"{where}: batch_size must be at least 1")
    if recipe.augment_shift < 0:
        raise G3VLAError(f"{where}: augment_shift must not be negative")
    if recipe.small.stem not in STEMS:
        raise G3VLAError(f"{where}: small.stem '{recipe.small.stem}' is not one of {', '.join(STEMS)}")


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
    geometry = dataclasses.replace(recipe.geometry, ray_embedding=recipe.geometry.ray_embedding and not no_ray, prope=recipe.geometry.prope and not no_prope)
    pi0 = dataclasses.replace(recipe.pi0, pretrained=pretrained) if pretrained is not None else recipe.pi0
    out = dataclasses.replace(
        recipe,
        policy=policy or recipe.policy,
        stages=tuple(stages),
        geometry=geometry,
        pi0=pi0,
        batch_size=batch_size or recipe.batch_size,
        workers=recipe.workers if workers is None else workers,
        seed=recipe.seed if seed is None else seed,
    )
    check_recipe(out, f"recipe '{recipe.name}'")
    return out

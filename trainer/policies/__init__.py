"""Policies behind one interface (base.G3Policy): `small` (CPU) and `pi0` (LeRobot's PI0)."""

from __future__ import annotations

from cache_schemas.errors import G3VLAError
from trainer.data_spec import DataSpec
from trainer.policies.base import G3Policy, PolicyOutput

__all__ = ["G3Policy", "PolicyOutput", "build_policy"]


def build_policy(recipe, spec: DataSpec) -> G3Policy:
    """The recipe's policy for data of `spec`; refuses a cache with fewer views than it expects."""
    if recipe.num_views is not None and spec.num_views != recipe.num_views:
        fewer = "fewer" if spec.num_views < recipe.num_views else "more"
        raise G3VLAError(
            f"the cache has {spec.num_views} camera view(s) ({', '.join(spec.cameras)}), {fewer} than the "
            f"{recipe.policy} policy of recipe '{recipe.name}' expects ({recipe.num_views})"
        )
    if recipe.policy == "small":
        from trainer.policies.small import SmallPolicy

        return SmallPolicy(spec, recipe.small, recipe.geometry, recipe.point_head)
    if recipe.policy == "pi0":
        from trainer.policies.pi0 import PI0G3Policy

        return PI0G3Policy(spec, recipe.pi0, recipe.geometry, recipe.point_head)
    raise G3VLAError(f"unknown policy '{recipe.policy}'")

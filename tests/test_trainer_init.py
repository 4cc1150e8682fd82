"""Zero initialisation (the ray embedding leaves the tokens unchanged, the point head outputs zeros)
and the curriculum's freezing (stage 1 leaves every non-geometry parameter bit-identical; stage 2
moves them)."""

from __future__ import annotations

import torch
from safetensors.torch import load_file
from support.trainer import run, tiny_recipe

from trainer.data_spec import DataSpec
from trainer.point_head import PointHead, PointHeadConfig
from trainer.policies import build_policy
from trainer.ray_embedding import RayEmbedding
from trainer.recipe import recipe_from_dict

SPEC = DataSpec(cameras=("front", "side"), state_dim=8, action_dim=7, chunk_size=4, image_size=224, fps=10)


def _K(b: int, v: int) -> torch.Tensor:
    K = torch.tensor([[190.0, 0, 100.8], [0, 194.9, 127.7], [0, 0, 1]])
    return K.expand(b, v, 3, 3).clone()


def test_ray_embedding_leaves_tokens_unchanged_at_step_0():
    emb = RayEmbedding(48)
    tokens = torch.randn(2, 2, 256, 48)
    assert torch.equal(emb(tokens, _K(2, 2)), tokens)
    # ... and is not a constant no-op: with weights it adds a K-dependent term.
    torch.nn.init.normal_(emb.proj.weight)
    assert not torch.equal(emb(tokens, _K(2, 2)), tokens)


def test_point_head_outputs_zeros_at_step_0():
    head = PointHead(48, PointHeadConfig())
    out = head(torch.randn(2, 3, 256, 48))
    assert out.shape == (2, 3, 3, 224, 224)
    assert (out == 0).all()


def test_a_fresh_policy_starts_with_zero_ray_embedding_and_zero_points():
    torch.manual_seed(0)
    policy = build_policy(recipe_from_dict(tiny_recipe()), SPEC)
    assert all((p == 0).all() for n, p in policy.named_parameters() if n.startswith("geometry.ray_embedding."))
    assert all((p == 0).all() for n, p in policy.named_parameters() if n.startswith(("point_head.ray_out.", "point_head.log_z_out.")))


def _initial_state(recipe: dict) -> dict[str, torch.Tensor]:
    torch.manual_seed(recipe["seed"])  # what train() does before building the policy
    return {k: v.clone() for k, v in build_policy(recipe_from_dict(recipe), SPEC).state_dict().items()}


def test_stage_1_freezes_everything_but_geometry_and_stage_2_moves_it(trainer_cache, tmp_path):
    recipe = tiny_recipe(stage1_steps=2, stage2_steps=2, checkpoint_every=100)
    result = run(trainer_cache, tmp_path / "run", recipe)
    assert result.finished
    start = _initial_state(recipe)
    after1 = load_file(tmp_path / "run" / "checkpoints" / "step_0000002" / "model.safetensors")
    after2 = load_file(tmp_path / "run" / "checkpoints" / "step_0000004" / "model.safetensors")
    assert set(after1) == set(start)

    geometry = [k for k in start if k.startswith(("geometry.", "point_head."))]
    others = [k for k in start if k not in geometry]
    assert geometry and others
    frozen_moved = [k for k in others if not torch.equal(after1[k], start[k])]
    assert frozen_moved == [], f"stage 1 changed non-geometry parameters: {frozen_moved[:5]}"
    assert any(not torch.equal(after1[k], start[k]) for k in geometry), "stage 1 trained no geometry parameter"

    # The synthetic dataset's state is constant zero, so the state projection's weight has no gradient.
    no_signal = {"expert.state_in.weight"}
    unmoved = [k for k in others if k not in no_signal and torch.equal(after2[k], after1[k])]
    assert unmoved == [], f"stage 2 left parameters unchanged: {unmoved[:5]}"


def test_ray_embedding_equals_the_convolution_of_the_ray_map():
    emb = RayEmbedding(24).double()
    torch.nn.init.normal_(emb.proj.weight)
    torch.nn.init.normal_(emb.proj.bias)
    K = _K(2, 3).double()
    K[1, 2, 0, 2], K[0, 1, 1, 1] = 150.0, 120.0
    closed_form = emb(torch.zeros(2, 3, 256, 24, dtype=torch.float64), K)
    torch.testing.assert_close(closed_form, emb.convolve(K).double(), rtol=1e-5, atol=1e-4)
